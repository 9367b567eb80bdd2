"""Shared by the benchmark scripts: the Intel protocol, measured builds (in this process or a fresh
child), the training-scan validation split and result files.

The Intel protocol is the one of intel_quality.py: ``--holdout blocks:0.1:40 --seed 0`` on
../shared/data/intel/intel.gfs.log, then ``evaluate`` on the held-out scans (Ramos & Ott test
points, evaluate seed 0). Everything goes through the package's public pipeline functions; charts
are abhm_cli/charts.py's.

A build measured in a child process (``isolate=True``) reports that process's peak resident memory
(``VmHWM`` of /proc/self/status: ``ru_maxrss`` of a child would carry over the forking parent's
peak on Linux) and is not helped or hurt by what ran before it in the same interpreter. The child
is this file run as ``python benchmarks/_common.py --worker`` with a JSON task on stdin.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))
# A child measuring another revision of the package (``run_in_child(code=...)``) imports it from here.
CODE_ENV = "ABHM_BENCH_CODE"
if os.environ.get(CODE_ENV):
    sys.path.insert(0, os.environ[CODE_ENV])

INTEL = REPO.parent / "shared" / "data" / "intel" / "intel.gfs.log"
RESULTS = REPO / "benchmarks" / "results"
INTEL_HOLDOUT = "blocks:0.1:40"
INTEL_PROTOCOL = "held-out blocks:0.1:40, seed 0, Ramos & Ott test points (evaluate seed 0)"
# --quick: a smoke test of the script, not a measurement.
QUICK_TRAIN = {"train.iterations": 10, "train.batch_size": 1024}


# -- environment -------------------------------------------------------------------------------
def machine() -> dict[str, object]:
    cpu = ""
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__}


def intel_missing() -> bool:
    """True (after printing the note) when the Intel log is absent: the caller exits 0."""
    if INTEL.exists():
        return False
    print(f"skipped: {INTEL} not present (only in development checkouts)")
    return True


def peak_rss_mb() -> float:
    """VmHWM of this process in MiB."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    """VmRSS of this process in MiB (what it holds now)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def parse_sets(items: Sequence[str]) -> dict[str, str]:
    """``--set KEY=VALUE`` options (dotted setting names) as a flags dict."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE, e.g. samples.free_per_metre=0.5")
        out[key.strip()] = value.strip()
    return out


def common_arguments(parser: Any, name: str) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="tiny sizes and iterations: checks that the script works (not a measurement)")
    parser.add_argument("--threads", type=int,
                        help="torch CPU threads (train.threads; default: torch's, 1 with --quick)")
    parser.add_argument("--isolate", action="store_true",
                        help="run every build in a fresh child process (reports its peak memory)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any setting by its dotted name, applied to every build, e.g. train.batch_size=2048")
    parser.add_argument("--name", help=f"results file stem (default {name}, or {name}_quick with --quick)")


def train_flags(args: Any) -> dict[str, Any]:
    """--iterations, --threads, --set of a script as flags; --quick: QUICK_TRAIN and, unless --threads
    says otherwise, one torch thread (a smoke test that stays quick on a busy machine)."""
    flags: dict[str, Any] = {"train.iterations": getattr(args, "iterations", None), "train.threads": args.threads}
    if args.quick:
        flags.update(QUICK_TRAIN)
        if args.threads is None:
            flags["train.threads"] = 1
    flags.update(parse_sets(args.set))
    return {k: v for k, v in flags.items() if v is not None}


def result_name(args: Any, name: str) -> str:
    return args.name or (f"{name}_quick" if args.quick else name)


def intel_flags(**overrides: Any) -> dict[str, Any]:
    """Flags of a build under the Intel protocol, plus ``overrides`` (dotted names, None = default)."""
    flags: dict[str, Any] = {"holdout.spec": INTEL_HOLDOUT, "train.seed": 0}
    flags.update(overrides)
    return flags


# -- measured builds ---------------------------------------------------------------------------
def build_task(spec: dict[str, Any]) -> dict[str, Any]:
    """Build ``spec["logs"]`` with ``spec["flags"]`` into ``spec["out"]``; score it when asked.

    ``spec["test"]``: "held-out" (the build's own held-out scans), a list of test logs, or None.
    Returns sizes, timings (seconds, wall clock of this process), metrics and the peak memory.
    """
    from abhm_cli.config import resolve_settings
    from abhm_cli.evaluate import EvaluateOptions, evaluate
    from abhm_cli.pipeline import build

    try:
        from abhm_cli.model_file import open_model
    except ImportError:  # a revision before abhm_cli/model_file.py (run_in_child(code=...))
        from abhm_cli.pipeline import open_model

    rss_start = rss_mb()
    settings = resolve_settings(None, spec.get("flags") or {}, environ={})
    logs = [Path(p) for p in spec["logs"]]
    out = Path(spec["out"])
    started = time.monotonic()
    result = build(logs, out, settings, force=True)
    build_seconds = time.monotonic() - started
    data: dict[str, Any] = {
        "hinges": result.hinges, "samples": result.samples, "train_samples": result.train_samples,
        "held_out_scans": result.held_out_scans, "steps": result.train.steps,
        "build_seconds": build_seconds, "train_seconds": result.train.seconds,
        # reading the logs, sampling, placing hinges, writing the model: everything but the SVI loop
        "other_seconds": build_seconds - result.train.seconds,
        "step_ms": 1000.0 * result.train.seconds / max(result.train.steps, 1),
        "rebuilds": getattr(result.train, "rebuilds", None),  # neighbour-list rebuilds (absent in older code)
        "model_path": str(result.model_path), "settings": settings.to_dict(),
    }
    loaded = open_model(result.model_path)
    weights = loaded.arrays["weight_mean"]
    data["kernels_per_hinge"] = int(weights.shape[1])
    data["mean_abs_weight_per_kernel"] = [float(abs(weights[:, r]).mean()) for r in range(weights.shape[1])]
    test = spec.get("test")
    if test:
        test_logs = logs if test == "held-out" else [Path(p) for p in test]
        started = time.monotonic()
        report = evaluate(loaded, test_logs, out / "report", options=EvaluateOptions(seed=0), force=True)
        data["eval_seconds"] = time.monotonic() - started
        abhm = report.data["results"][0]
        data.update({k: abhm[k] for k in ("auc", "mnll", "accuracy", "brier", "ece")})
        data["protocol"] = report.data["protocol"]
        data["test_points"] = report.data["test_points"]["count"]
    data["rss_start_mb"] = rss_start
    data["peak_rss_mb"] = peak_rss_mb()
    return data


def measure_build(logs: Sequence[Path], flags: dict[str, Any], out: Path, *, test: str | Sequence[Path] | None = "held-out",
                  isolate: bool = False, timeout: float | None = None) -> dict[str, Any]:
    """One measured build (``build_task``), here or in a fresh child process (``isolate``)."""
    spec = {"logs": [str(p) for p in logs], "flags": flags, "out": str(out),
            "test": test if test in (None, "held-out") else [str(p) for p in test]}  # type: ignore[union-attr]
    if isolate:
        data = run_in_child("_common", "build_task", spec, timeout=timeout)
    else:
        _warm_up(spec)
        data = build_task(spec)
    data["isolated"] = isolate
    if not isolate:
        data["peak_rss_mb"] = None   # this process's peak says nothing about one build
    return data


_WARM: list[bool] = []


def _warm_up(spec: dict[str, Any]) -> None:
    """Once per process, a one-step build and evaluation of the same logs: the first build in an
    interpreter pays for lazy imports and first calls (about a second), which would bias whichever
    configuration a script happens to measure first."""
    if _WARM:
        return
    _WARM.append(True)
    flags = {**(spec.get("flags") or {}), "train.iterations": 1, "model.hinge_spacing": 4.0,
             "model.aggregation_lengthscales": []}
    flags.pop("model.priors.lengthscale", None)  # the default lengthscale of 4 m hinges
    with tempfile.TemporaryDirectory(prefix="abhm-warm-") as tmp:
        build_task({**spec, "flags": flags, "out": str(Path(tmp) / "model")})


def run_in_child(module: str, function: str, spec: dict[str, Any], *, timeout: float | None = None,
                 code: Path | None = None) -> dict[str, Any]:
    """``benchmarks/<module>.py:<function>(spec)`` in a fresh interpreter; its JSON-able return value.

    The child's own import time is not part of anything it measures. ``code``: a folder holding
    another revision's ``abhm_cli`` (``checkout``), imported by the child instead of this one.
    """
    task = json.dumps({"module": module, "function": function, "spec": spec})
    env = {**os.environ, CODE_ENV: str(code)} if code is not None else None
    with tempfile.TemporaryDirectory(prefix="abhm-bench-") as tmp:
        out_path, err_path = Path(tmp) / "out.json", Path(tmp) / "stderr.txt"
        with open(err_path, "w") as err:
            proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", str(out_path)],
                                  input=task, text=True, stdout=subprocess.DEVNULL, stderr=err, timeout=timeout,
                                  cwd=REPO, env=env)
        if proc.returncode != 0 or not out_path.exists():
            tail = err_path.read_text()[-3000:]
            raise RuntimeError(f"benchmark child {module}.{function} failed (exit {proc.returncode}):\n{tail}")
        return json.loads(out_path.read_text())


def _worker(out_path: str) -> int:
    task = json.loads(sys.stdin.read())
    function: Callable[[dict[str, Any]], Any] = getattr(importlib.import_module(task["module"]), task["function"])
    result = function(task["spec"])
    Path(out_path).write_text(json.dumps(result, default=_json_default))
    return 0


def _json_default(value: Any) -> Any:
    """numpy values and paths as JSON. Not abhm_cli.reports.json_default: a child may import another
    revision's abhm_cli (``run_in_child(code=...)``), which need not have it."""
    import numpy as np

    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value))


def checkout(revision: str, into: Path) -> Path:
    """The package as it was at ``revision`` (git archive of abhm_cli/ into ``into``), for measuring
    the current code against it in the same run."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", revision, "abhm_cli"], capture_output=True, check=False)
    if archive.returncode != 0:
        raise RuntimeError(f"git archive {revision} failed (a shallow clone?): {archive.stderr.decode()[-300:]}")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


# -- the validation split inside the training scans ----------------------------------------------
def intel_training_scans(flags: dict[str, Any] | None = None) -> tuple[list[Any], list[int]]:
    """(scans a build under the Intel protocol trains on, the held-out test scan indices).

    The test blocks are computed exactly as ``build`` does (same samples, fraction, block length
    and seed), so validation never touches them.
    """
    import numpy as np

    from abhm_cli.config import parse_holdout, resolve_settings
    from abhm_cli.inputs import describe_inputs, iter_scans, load_samples
    from abhm_cli.samples import SampleStats, holdout_blocks

    settings = resolve_settings(None, intel_flags(**(flags or {})), environ={})
    inputs = describe_inputs([INTEL])
    samples = load_samples(inputs, settings, SampleStats())
    fraction, length = parse_holdout(settings.holdout.spec)  # type: ignore[misc]
    held = holdout_blocks(samples.scan_indices(), fraction, length, settings.train.seed)
    held_set = set(np.asarray(held).tolist())
    scans = [s for s in iter_scans(inputs, settings) if s.index not in held_set]
    return scans, sorted(held_set)


def validation_splits(scans: list[Any], workdir: Path, *, folds: int, fraction: float, block: int,
                      seed: int) -> list[tuple[Path, Path]]:
    """(fit log, validation log) pairs as CSV scan logs, in blocks of ``block`` consecutive scans.

    ``folds`` >= 2: k-fold over the blocks (each block validates once); ``folds`` 1: one split
    validating on ``fraction`` of the blocks. Blocks are assigned at random with ``seed``.
    """
    import numpy as np

    from abhm_cli.formats.csv_scans import write_csv_scans

    n_blocks = math.ceil(len(scans) / block)
    if n_blocks < 2:
        raise ValueError(f"{len(scans)} scans make fewer than two blocks of {block}")
    order = np.random.default_rng(seed).permutation(n_blocks)
    if folds >= 2:
        groups = [set(order[f::folds].tolist()) for f in range(min(folds, n_blocks))]
    else:
        k = min(max(1, round(fraction * n_blocks)), n_blocks - 1)
        groups = [set(order[:k].tolist())]
    workdir.mkdir(parents=True, exist_ok=True)
    pairs = []
    for f, group in enumerate(groups):
        fit = [s for i, s in enumerate(scans) if i // block not in group]
        val = [s for i, s in enumerate(scans) if i // block in group]
        fit_path, val_path = workdir / f"fold{f}_fit.csv", workdir / f"fold{f}_validate.csv"
        write_csv_scans(fit_path, fit)
        write_csv_scans(val_path, val)
        pairs.append((fit_path, val_path))
    return pairs


# -- results -------------------------------------------------------------------------------------
def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def peak_header(args: Any) -> list[str]:
    """The peak-memory column of a table, present when the builds ran isolated (--isolate)."""
    return ["peak MB"] if getattr(args, "isolate", False) else []


def peak_cell(args: Any, run: dict[str, Any]) -> list[str]:
    return [fmt(run.get("peak_rss_mb"), 0)] if getattr(args, "isolate", False) else []


def fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.{digits}f}"
    return str(value)


def write_results(name: str, data: dict[str, Any], markdown: list[str]) -> None:
    """benchmarks/results/NAME.json and NAME.md; the Markdown is printed too."""
    from abhm_cli.reports import json_default

    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(data, indent=2, default=json_default) + "\n")
    text = "\n".join(markdown).rstrip() + "\n"
    (RESULTS / f"{name}.md").write_text(text)
    print(text, end="")


@contextlib.contextmanager
def workspace(keep: Path | None = None) -> Any:
    """A scratch folder for models and logs (removed afterwards unless ``keep`` names one)."""
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        yield keep
        return
    tmp = Path(tempfile.mkdtemp(prefix="abhm-bench-"))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        raise SystemExit(_worker(sys.argv[2]))
    raise SystemExit("benchmarks/_common.py is a helper module; run one of the benchmark scripts")
