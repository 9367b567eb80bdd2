"""Torch-profiler tables of training steps on Intel, for this tree and another revision (issue 9).

    .venv/bin/python benchmarks/profile_step.py                 # this tree and 275558b
    .venv/bin/python benchmarks/profile_step.py --against none   # this tree only
    .venv/bin/python benchmarks/profile_step.py --quick          # smoke test (not a measurement)

Each revision runs in a fresh process (``_common.run_in_child``, the revision's abhm_cli from
``git archive``): the default Intel build's samples (held out like ``make bench``), its model and
trainer, ``--warm`` steps, then ``--steps`` steps in the kernel-learning phase timed by wall clock and
one profiled pass of ``--profiled`` steps (torch.profiler, CPU, sorted by self CPU time). Writes
benchmarks/results/profile_step.{json,md} (``_quick`` with --quick).
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path
from typing import Any

import _common as c


def profile_task(spec: dict[str, Any]) -> dict[str, Any]:
    """Build the trainer of the default Intel build with whatever abhm_cli this process imports."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from abhm_cli.config import resolve_settings
    from abhm_cli.model import build as model_build
    from abhm_cli.samples import SampleStats, holdout_blocks
    from abhm_cli.train import Trainer

    try:
        from abhm_cli.inputs import describe_inputs, load_samples
    except ImportError:  # a revision before abhm_cli/inputs.py (run_in_child(code=...))
        from abhm_cli.pipeline import describe_inputs, load_samples

    settings = resolve_settings(None, c.intel_flags(), environ={})
    samples = load_samples(describe_inputs([c.INTEL]), settings, SampleStats())
    train = samples.without_scans(holdout_blocks(samples.scan_indices(), 0.1, 40, 0))
    bounds = model_build.hinge_bounds(train.extent_points(), settings.model.bounds_margin)
    if hasattr(model_build, "plan_hinges"):
        plan = model_build.plan_hinges(train, bounds, settings.model, 0)
        model = model_build.make_model(plan, settings.model, train.occupied_fraction)
    else:  # before the data placement (275558b)
        model = model_build.make_model(bounds, settings.model, train.occupied_fraction, 0)
    trainer = Trainer(model, train, settings.train, Path(spec["out"]) / "checkpoint")
    steps = getattr(trainer, "iterations", None) or settings.train.iterations
    if hasattr(torch, "use_deterministic_algorithms") and not hasattr(trainer, "iterations"):
        torch.use_deterministic_algorithms(True)  # what the old Trainer.train ran under
    if settings.train.threads:
        torch.set_num_threads(settings.train.threads)
    trainer.step = int(0.3 * steps)  # past the warm-up: positions and lengthscales learn
    # as Trainer.train runs its steps (threads, the batch-preparing thread), where the revision has it
    with (trainer.running() if hasattr(trainer, "running") else contextlib.nullcontext()):
        for _ in range(spec["warm"]):
            trainer.run_step()
        started = time.perf_counter()
        for _ in range(spec["steps"]):
            trainer.run_step()
        ms = 1000 * (time.perf_counter() - started) / spec["steps"]
        threads = torch.get_num_threads()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(spec["profiled"]):
                trainer.run_step()
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=spec["rows"])
    return {"ms_per_step": ms, "hinges": model.hinges, "batch": trainer.batch, "steps_in_build": steps,
            "torch_threads": threads, "table": table}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", default="275558b", help="revision profiled beside this tree ('none': skip)")
    parser.add_argument("--warm", type=int, default=30)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--profiled", type=int, default=50)
    parser.add_argument("--rows", type=int, default=25)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--name")
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    if args.quick:
        args.warm, args.steps, args.profiled = 2, 5, 3
    runs: dict[str, dict[str, Any]] = {}
    with c.workspace() as work:
        spec = {"warm": args.warm, "steps": args.steps, "profiled": args.profiled, "rows": args.rows}
        if args.against != "none":
            code = c.checkout(args.against, work / "baseline_code")
            runs[args.against] = c.run_in_child("profile_step", "profile_task", {**spec, "out": str(work / "b")},
                                                code=code)
        runs["this tree"] = c.run_in_child("profile_step", "profile_task", {**spec, "out": str(work / "a")})
    name = c.result_name(args, "profile_step")
    md = [f"# One training step, profiled ({name})", "",
          f"Machine: {c.machine()['cpu']} ({c.machine()['cores']} cores). Intel default build, steps in the "
          f"kernel-learning phase; {args.steps} steps timed, {args.profiled} profiled.", ""]
    md += c.markdown_table(["code", "hinges", "batch", "torch threads", "ms per step"],
                           [[k, r["hinges"], r["batch"], r["torch_threads"], c.fmt(r["ms_per_step"], 2)]
                            for k, r in runs.items()]) + [""]
    for key, run in runs.items():
        md += [f"## {key}", "", "```", run["table"], "```", ""]
    c.write_results(name, {"machine": c.machine(), "runs": runs}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
