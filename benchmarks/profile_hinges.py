"""Where a training step's time goes as the hinges grow: torch-profiler tables at two grid spacings.

    .venv/bin/python benchmarks/profile_hinges.py [--spacings 0.35,0.175] [--steps 200] [--rows 14]

Intel, every scan (no hold-out), grid placement (halving the spacing gives 4x the hinges), the
default training for ``--steps`` steps in this process, one torch thread plus the batch-preparing
thread as in a build. For each spacing: hinges, ms per step, neighbour-index rebuilds and the
operators by self CPU time. Writes benchmarks/results/profile_hinges.{json,md}.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as c


def profile_spacing(spacing: float, steps: int, rows: int) -> dict[str, Any]:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from abhm_cli.config import resolve_settings
    from abhm_cli.inputs import describe_inputs, load_samples
    from abhm_cli.model.build import hinge_bounds, make_model, plan_hinges
    from abhm_cli.samples import SampleStats
    from abhm_cli.train import Trainer

    settings = resolve_settings(None, {"model.placement": "grid", "model.hinge_spacing": spacing,
                                       "train.iterations": steps, "holdout.spec": "none"}, environ={})
    samples = load_samples(describe_inputs([c.INTEL]), settings, SampleStats())
    bounds = hinge_bounds(samples.extent_points(), settings.model.bounds_margin)
    torch.manual_seed(settings.train.seed)
    plan = plan_hinges(samples, bounds, settings.model, settings.train.seed)
    model = make_model(plan, settings.model, samples.occupied_fraction)
    with tempfile.TemporaryDirectory(prefix="abhm-prof-") as tmp:
        trainer = Trainer(model, samples, settings.train, Path(tmp) / "checkpoint.npz")
        started = time.monotonic()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            result = trainer.train()
        wall = time.monotonic() - started
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
    return {"spacing": spacing, "hinges": model.hinges, "steps": result.steps, "ms_per_step": 1000 * wall / result.steps,
            "rebuilds": trainer.rebuilds, "table": table}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--spacings", default="0.35,0.175")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--rows", type=int, default=14)
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    runs = [c.run_in_child("profile_hinges", "profile_task", {"spacing": float(s), "steps": args.steps, "rows": args.rows})
            for s in args.spacings.split(",")]
    md = [f"# A training step as the hinges grow (profile_hinges)", "",
          f"Machine: {c.machine()['cpu']} ({c.machine()['cores']} cores). Intel, every scan, grid placement, "
          f"{args.steps} steps profiled whole (warm-up phase included), each spacing in a fresh process.", ""]
    md += c.markdown_table(["spacing m", "hinges", "ms per step (profiled)", "neighbour-index rebuilds"],
                           [[r["spacing"], r["hinges"], c.fmt(r["ms_per_step"], 1), r["rebuilds"]] for r in runs])
    for r in runs:
        md += ["", f"## spacing {r['spacing']} m ({r['hinges']} hinges)", "", "```", r["table"].rstrip(), "```"]
    c.write_results("profile_hinges", {"runs": runs, "machine": c.machine()}, md)
    print("\n".join(md))
    return 0


def profile_task(spec: dict[str, Any]) -> dict[str, Any]:
    return profile_spacing(spec["spacing"], spec["steps"], spec["rows"])


if __name__ == "__main__":
    raise SystemExit(main())
