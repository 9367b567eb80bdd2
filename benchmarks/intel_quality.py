"""Intel Research Lab benchmark: ABHM vs an occupancy grid on the classic held-out-blocks split.

    .venv/bin/python benchmarks/intel_quality.py [--iterations N] [--hinge-spacing S]

Builds with default settings and `--holdout blocks:0.1:40 --seed 0`, evaluates both methods on the
same held-out test points (GUIDE §5) and writes benchmarks/results/intel_quality.{json,md}.
Needs ../shared/data/intel/intel.gfs.log (development checkouts only); exits 0 with a note if absent.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from abhm_cli.config import resolve_settings  # noqa: E402
from abhm_cli.evaluate import EvaluateOptions, evaluate  # noqa: E402
from abhm_cli.pipeline import build, open_model  # noqa: E402

INTEL = REPO.parent / "shared" / "data" / "intel" / "intel.gfs.log"
RESULTS = REPO / "benchmarks" / "results"


def machine() -> dict[str, object]:
    cpu = ""
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--hinge-spacing", type=float)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any setting by its dotted name, e.g. samples.free_per_metre=0.5")
    parser.add_argument("--name", default="intel_quality")
    args = parser.parse_args()
    if not INTEL.exists():
        print(f"skipped: {INTEL} not present (only in development checkouts)")
        return 0
    flags = {"holdout.spec": "blocks:0.1:40", "train.seed": 0, "train.iterations": args.iterations,
             "model.hinge_spacing": args.hinge_spacing}
    flags.update(dict(item.split("=", 1) for item in args.set))
    settings = resolve_settings(None, flags, environ={})
    with tempfile.TemporaryDirectory() as tmp:
        started = time.monotonic()
        result = build([INTEL], Path(tmp) / "model", settings)
        build_seconds = time.monotonic() - started
        report = evaluate(open_model(result.model_path), [INTEL], Path(tmp) / "report",
                          options=EvaluateOptions(seed=0, baselines=["ogm"]))
    abhm, ogm = report.data["results"]
    data = {
        "dataset": "intel.gfs.log", "protocol": "held-out blocks:0.1:40, seed 0, Ramos & Ott test points",
        "settings": settings.to_dict(), "machine": machine(),
        "samples": result.samples, "train_samples": result.train_samples, "hinges": result.hinges,
        "held_out_scans": result.held_out_scans, "test_points": report.data["test_points"],
        "build_seconds": round(build_seconds, 1), "train_seconds": round(result.train.seconds, 1),
        "abhm": {k: abhm[k] for k in ("auc", "mnll", "accuracy", "brier", "ece")},
        "ogm": {k: ogm[k] for k in ("auc", "mnll", "accuracy", "brier", "ece")},
        "ogm_build_seconds": round(ogm["build_seconds"], 2),
        "paper_abhm_intel": {"auc": 0.994, "mnll": 0.093},
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(data, indent=2) + "\n")
    md = [
        f"# Intel benchmark ({args.name})", "",
        f"Machine: {data['machine']['cpu']} ({data['machine']['cores']} cores), torch {data['machine']['torch']}.",
        f"Split: {data['protocol']}; {data['held_out_scans']} held-out scans, {data['test_points']['count']} test points.",
        f"ABHM: {data['hinges']} hinges, {data['train_samples']} training samples of {data['samples']}, "
        f"{settings.train.iterations} iterations.", "",
        "| method | AUC | MNLL | ECE | build s |", "|---|---|---|---|---|",
        f"| ABHM | {abhm['auc']:.4f} | {abhm['mnll']:.4f} | {abhm['ece']:.4f} | {data['build_seconds']:.1f} |",
        f"| OGM (0.1 m) | {ogm['auc']:.4f} | {ogm['mnll']:.4f} | {ogm['ece']:.4f} | {data['ogm_build_seconds']:.1f} |",
        "| paper ABHM (GTX 1080 Ti) | 0.994 | 0.093 | | ~600 |", "",
    ]
    (RESULTS / f"{args.name}.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
