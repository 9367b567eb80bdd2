"""One training step's kernel work and the neighbour-index rebuild, timed part by part.

    .venv/bin/python benchmarks/step_profile.py                    # simulated building, 1 and 2 threads
    .venv/bin/python benchmarks/step_profile.py --model M.npz       # the hinges of a saved model
    .venv/bin/python benchmarks/step_profile.py --against HEAD      # also that revision's code, same rounds
    .venv/bin/python benchmarks/step_profile.py --quick             # smoke test (not a measurement)

Parts, on one minibatch of ``--batch`` points (default 4096, the training default):

- ``pairs``: ``HingeIndex.pairs(xy)``, the (point, hinge) candidates;
- ``forward``: ``kernel_sum_pairs`` on those pairs (the table needs no gradient: no autograd graph);
- ``step``: what ``Trainer.run_step`` spends on kernels: the hinge table as a ``torch.cat`` of leaf
  columns (as ``ABHM.hinge_table`` makes it), pairs, forward and the hand-written backward into the leaves;
- ``rebuild``: ``HingeIndex(positions, reach)``, done whenever a hinge mean leaves its slack.

Without ``--model`` the hinges are a simulated building like the Intel default model (surface hinges
every 0.1 m on both faces of 5 m rooms' walls, radius 0.21 m; open-space hinges on a 0.35 m grid,
radius 0.735 m; the reach adds the trainer's slack), and the minibatch is half wall hits, half free
points. With ``--model`` the table is a draw of the model's posterior and the points are random hinge
positions plus N(0, 0.3 m) noise. Every part runs in interleaved rounds (each implementation once per
round) and reports the best CPU time (``time.process_time``) and wall time, and the median CPU time:
the machine is shared, so compare figures of one run only. ``--against REV`` loads
``abhm_cli/model/{neighbours,kernel_sum}.py`` of a git revision next to the working tree's and checks
that both give the same sums and gradients. Writes benchmarks/results/step_profile[_quick].{json,md}.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from _common import REPO, machine, markdown_table, write_results

import abhm_cli  # noqa: F401  (first: sets the short OpenMP spin the CLI runs with)
import torch

from abhm_cli.model import kernel_sum, neighbours

SLACK_FRACTION = 0.25  # abhm_cli.train.SLACK_FRACTION: the reach is radius * (1 + this)
PARTS = ("pairs", "forward", "step", "rebuild")


class Case:
    """Hinge table (M + 1, 3 + 4R) with its padding row, index positions and reach, minibatch points."""

    def __init__(self, table: torch.Tensor, kernels: int, positions: torch.Tensor, reach: torch.Tensor,
                 xy: torch.Tensor, source: str) -> None:
        self.table, self.kernels, self.positions, self.reach = table, kernels, positions, reach
        self.xy, self.source = xy, source


def simulated(batch: int, size: float, seed: int = 0) -> Case:
    g = torch.Generator().manual_seed(seed)
    room = 5.0
    lines = torch.arange(0.0, size + 1e-9, room)
    along = torch.arange(0.0, size, 0.1)
    walls = []
    for face in (-0.05, 0.05):
        for c in lines.tolist():
            walls.append(torch.stack([torch.full_like(along, c + face), along], 1))
            walls.append(torch.stack([along, torch.full_like(along, c + face)], 1))
    surface = torch.cat(walls)
    grid = torch.arange(0.0, size, 0.35)
    open_space = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    pos = torch.cat([surface, open_space])
    radius = torch.cat([torch.full((surface.shape[0],), 0.21), torch.full((open_space.shape[0],), 0.735)])
    lengthscale = radius / 3.0
    m = pos.shape[0]
    gamma = (1.0 / (2.0 * lengthscale**2))[:, None] * torch.exp(0.2 * torch.randn(m, 2, generator=g))
    w_mean = 2.4 * torch.randn(m, 1, generator=g)
    w_var = 8.0 * torch.rand(m, 1, generator=g)
    rows = torch.cat([pos, gamma, w_mean, w_var, (radius**2)[:, None]], 1)
    table = torch.cat([rows, torch.zeros(1, rows.shape[1])])
    hits = surface[torch.randint(0, surface.shape[0], (batch // 2,), generator=g)]
    hits = hits + 0.02 * torch.randn(hits.shape, generator=g)
    free = torch.rand(batch - batch // 2, 2, generator=g) * size
    return Case(table, 1, pos, radius * (1 + SLACK_FRACTION), torch.cat([hits, free]),
                f"simulated {size:g} x {size:g} m building, {surface.shape[0]} surface + {open_space.shape[0]} open hinges")


def from_model(path: Path, batch: int) -> Case:
    from abhm_cli.model_file import open_model

    model = open_model(path).model
    with torch.no_grad():
        table = model.hinge_table()
    pos = model.position_mean.detach()
    g = torch.Generator().manual_seed(0)
    xy = pos[torch.randint(0, pos.shape[0], (batch,), generator=g)] + 0.3 * torch.randn(batch, 2, generator=g)
    return Case(table.detach(), model.kernels_per_hinge, pos, model.hinge_radius * (1 + SLACK_FRACTION), xy,
                f"{path.name}: {pos.shape[0]} hinges, {model.kernels_per_hinge} kernel(s) each")


def load_revision(rev: str) -> tuple[ModuleType, ModuleType]:
    """``neighbours`` and ``kernel_sum`` as they were at git revision ``rev``."""
    modules = []
    folder = Path(tempfile.mkdtemp(prefix="step_profile_"))
    for name in ("neighbours", "kernel_sum"):
        source = subprocess.run(["git", "show", f"{rev}:abhm_cli/model/{name}.py"], cwd=REPO, check=True,
                                capture_output=True, text=True).stdout
        file = folder / f"{name}_at_rev.py"
        file.write_text(source)
        spec = importlib.util.spec_from_file_location(f"{name}_at_rev", file)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        modules.append(module)
    if not hasattr(modules[1], "kernel_sum_pairs"):
        raise SystemExit(f"{rev}: abhm_cli/model/kernel_sum.py has no kernel_sum_pairs to compare with")
    return modules[0], modules[1]


def parts(case: Case, nb: ModuleType, ks: ModuleType) -> dict[str, Callable[[], Any]]:
    """The timed callables of one implementation."""
    index = nb.HingeIndex(case.positions, case.reach)
    t, r = case.table, case.kernels
    # positions, gamma_x, gamma_y, w_mean, w_var: the leaves ABHM.hinge_table concatenates
    leaves = [t[:, a:b].clone().requires_grad_(True) for a, b in ((0, 2), (2, 2 + r), (2 + r, 2 + 2 * r),
                                                                 (2 + 2 * r, 2 + 3 * r), (2 + 3 * r, 2 + 4 * r))]
    g = torch.Generator().manual_seed(1)
    grads = [torch.randn(case.xy.shape[0], generator=g), torch.rand(case.xy.shape[0], generator=g)]

    def step() -> list[torch.Tensor]:
        table = torch.cat(leaves + [t[:, -1:]], dim=1)
        mean, var = ks.kernel_sum_pairs(case.xy, *index.pairs(case.xy), table, r)
        torch.autograd.backward([mean, var], grads)
        out = [mean.detach()] + [leaf.grad for leaf in leaves]  # type: ignore[misc]
        for leaf in leaves:
            leaf.grad = None
        return out

    pairs = index.pairs(case.xy)
    return {"pairs": lambda: index.pairs(case.xy), "forward": lambda: ks.kernel_sum_pairs(case.xy, *pairs, t, r),
            "step": step,
            "rebuild": lambda: nb.HingeIndex(case.positions, case.reach), "index": lambda: index}


def race(impls: dict[str, dict[str, Callable[[], Any]]], part: str, rounds: int) -> dict[str, dict[str, float]]:
    """Interleaved rounds of one part: per implementation best CPU, best wall and median CPU (ms)."""
    for fns in impls.values():
        fns[part]()
    cpu: dict[str, list[float]] = {k: [] for k in impls}
    wall: dict[str, list[float]] = {k: [] for k in impls}
    for _ in range(rounds):
        for name, fns in impls.items():
            c0, w0 = time.process_time(), time.perf_counter()
            fns[part]()
            cpu[name].append(time.process_time() - c0)
            wall[name].append(time.perf_counter() - w0)
    return {k: {"cpu_ms": 1e3 * min(cpu[k]), "wall_ms": 1e3 * min(wall[k]),
                "median_cpu_ms": 1e3 * statistics.median(cpu[k])} for k in impls}


def max_difference(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """Largest difference of the step's outputs relative to each one's largest magnitude."""
    return max(float((x - y).abs().max() / y.abs().max().clamp(min=1e-30)) for x, y in zip(a, b))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, help="a saved model (.npz) whose hinges to use")
    parser.add_argument("--batch", type=int, default=4096, help="minibatch points (default 4096)")
    parser.add_argument("--size", type=float, default=30.0, help="simulated building side in metres (default 30)")
    parser.add_argument("--threads", default=None, help="comma-separated torch thread counts (default 1,2; 1 with --quick)")
    parser.add_argument("--rounds", type=int, default=None, help="rounds per part (default 30, --quick 3; the rebuild a quarter of them)")
    parser.add_argument("--against", metavar="REV", help="also time this git revision's neighbours / kernel_sum")
    parser.add_argument("--quick", action="store_true", help="small building, few rounds: checks the script works")
    parser.add_argument("--name", help="results file stem (default step_profile, or step_profile_quick)")
    args = parser.parse_args()

    size = 8.0 if args.quick else args.size
    case = from_model(args.model, args.batch) if args.model else simulated(args.batch, size)
    threads = [int(t) for t in (args.threads or ("1" if args.quick else "1,2")).split(",")]
    rounds = args.rounds or (3 if args.quick else 30)
    impls = {"now": parts(case, neighbours, kernel_sum)}
    if args.against:
        impls[args.against] = parts(case, *load_revision(args.against))
    index = impls["now"]["index"]()
    point, _ = index.pairs(case.xy)
    inside = int((impls["now"]["forward"]()[0] != 0).sum())
    data: dict[str, Any] = {
        "machine": machine(), "case": case.source, "batch": args.batch, "hinges": int(case.positions.shape[0]),
        "pairs": int(point.shape[0]), "index_entries": sum(int(lists.members.numel()) for lists in index._lists),
        "points_with_hinges": inside, "quick": args.quick, "load_average": os.getloadavg(), "results": [],
    }
    if args.against:
        data["max_relative_difference"] = max_difference(impls["now"]["step"](), impls[args.against]["step"]())
    before = torch.get_num_threads()
    rows = []
    try:
        for n in threads:
            torch.set_num_threads(n)
            for part in PARTS:
                got = race(impls, part, max(2, rounds // 4) if part == "rebuild" else rounds)
                for name, r in got.items():
                    data["results"].append({"threads": n, "part": part, "code": name, **r})
                    rows.append([n, part, name, f"{r['cpu_ms']:.2f}", f"{r['wall_ms']:.2f}", f"{r['median_cpu_ms']:.2f}"])
    finally:
        torch.set_num_threads(before)
    text = [f"# Kernel step profile{' (--quick: smoke test, not a measurement)' if args.quick else ''}", "",
            f"{case.source}; batch {args.batch}, {data['pairs']} candidate pairs, {data['index_entries']} index "
            f"entries; CPU {data['machine']['cpu']} ({data['machine']['cores']} cores, load average "
            f"{data['load_average'][0]:.1f} at the start). Best of {rounds} interleaved "
            f"rounds (rebuild: {max(2, rounds // 4)}), milliseconds.", ""]
    if args.against:
        text += [f"Largest relative difference of sums and gradients, working tree vs {args.against}: "
                 f"{data['max_relative_difference']:.2e}", ""]
    text += markdown_table(["threads", "part", "code", "CPU ms", "wall ms", "median CPU ms"], rows)
    write_results(args.name or ("step_profile_quick" if args.quick else "step_profile"), data, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
