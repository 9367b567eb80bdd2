"""Shared by the benchmark scripts: the Intel protocol, measured builds (in this process or a fresh
child), the training-scan validation split, result files and simple PNG line charts.

The Intel protocol is the one of intel_quality.py: ``--holdout blocks:0.1:40 --seed 0`` on
../shared/data/intel/intel.gfs.log, then ``evaluate`` on the held-out scans (Ramos & Ott test
points, evaluate seed 0). Everything goes through the package's public pipeline functions.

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


# -- charts --------------------------------------------------------------------------------------
PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (OSError, ValueError, TypeError):
        return ImageFont.load_default()


def _linear_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    raw = (hi - lo) / max(count, 1)
    magnitude = 10.0 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * magnitude >= raw * 0.999)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    value = first
    while value <= hi + step * 1e-6:
        ticks.append(round(value / step) * step)
        value += step
    return ticks


def _log_ticks(lo: float, hi: float) -> list[float]:
    """Tick values (data units) for a log axis spanning 10**lo .. 10**hi."""
    decades = list(range(math.floor(lo), math.ceil(hi) + 1))
    ticks = [10.0 ** d for d in decades if lo - 1e-9 <= d <= hi + 1e-9]
    if len(ticks) < 2:
        ticks = [m * 10.0 ** d for d in decades for m in (1, 2, 5) if lo - 1e-9 <= math.log10(m * 10.0 ** d) <= hi + 1e-9]
    return ticks


def _label(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e5 or abs(value) < 1e-3:
        mantissa, exponent = f"{value:.0e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    return f"{value:.4g}"


def line_chart(series: Sequence[tuple[str, Sequence[float], Sequence[float]]], *, title: str, xlabel: str,
               ylabel: str, logx: bool = False, logy: bool = False,
               hlines: Sequence[tuple[float, str]] = (), size: tuple[int, int] = (560, 380)) -> Any:
    """Lines with markers, one per (label, xs, ys); dashed horizontal reference lines ``hlines``."""
    from PIL import Image, ImageDraw

    width, height = size
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    left, top, right, bottom = 74, 30, width - 16, height - 50
    tx = (lambda v: math.log10(v)) if logx else (lambda v: float(v))
    ty = (lambda v: math.log10(v)) if logy else (lambda v: float(v))

    def ok(v: float, log: bool) -> bool:
        return v is not None and math.isfinite(v) and (v > 0 or not log)

    xs = [tx(x) for _, sx, _ in series for x in sx if ok(x, logx)]
    ys = [ty(y) for _, _, sy in series for y in sy if ok(y, logy)]
    ys += [ty(y) for y, _ in hlines if ok(y, logy)]
    if not xs or not ys:
        draw.text((left, top), "no data", fill=(200, 0, 0), font=_font(12))
        return image

    def padded(values: list[float]) -> tuple[float, float]:
        lo, hi = min(values), max(values)
        if hi - lo < 1e-12:
            return lo - 0.5, hi + 0.5
        return lo - 0.06 * (hi - lo), hi + 0.06 * (hi - lo)

    (x0, x1), (y0, y1) = padded(xs), padded(ys)

    def px(x: float) -> float:
        return left + (x - x0) / (x1 - x0) * (right - left)

    def py(y: float) -> float:
        return bottom - (y - y0) / (y1 - y0) * (bottom - top)

    font = _font(11)
    xticks = _log_ticks(x0, x1) if logx else _linear_ticks(x0, x1)
    yticks = _log_ticks(y0, y1) if logy else _linear_ticks(y0, y1)
    for t in xticks:
        p = px(tx(t))
        draw.line([(p, top), (p, bottom)], fill=(232, 232, 232))
        label = _label(t)
        w = draw.textlength(label, font=font)
        draw.text((p - w / 2, bottom + 5), label, fill=(0, 0, 0), font=font)
    for t in yticks:
        p = py(ty(t))
        draw.line([(left, p), (right, p)], fill=(232, 232, 232))
        label = _label(t)
        w = draw.textlength(label, font=font)
        draw.text((left - 6 - w, p - 7), label, fill=(0, 0, 0), font=font)
    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    for y, label in hlines:
        if not ok(y, logy):
            continue
        p = py(ty(y))
        for s in range(left, right, 12):
            draw.line([(s, p), (min(s + 6, right), p)], fill=(120, 120, 120))
        draw.text((left + 6, p - 14), label, fill=(90, 90, 90), font=font)
    legend = []
    for i, (label, sx, sy) in enumerate(series):
        colour = PALETTE[i % len(PALETTE)]
        points = [(px(tx(x)), py(ty(y))) for x, y in zip(sx, sy) if ok(x, logx) and ok(y, logy)]
        if len(points) > 1:
            draw.line(points, fill=colour, width=2)
        for cx, cy in points:
            draw.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=colour)
        legend.append((label, colour))
    if legend:
        line_h = 15
        box_w = max(draw.textlength(label, font=font) for label, _ in legend) + 34
        box_h = line_h * len(legend) + 6
        drawn = []   # the lines' points, and 10 points along every segment between them
        for _, sx, sy in series:
            pts = [(px(tx(x)), py(ty(y))) for x, y in zip(sx, sy) if ok(x, logx) and ok(y, logy)]
            drawn += pts
            for (ax, ay), (bx, by) in zip(pts, pts[1:]):
                drawn += [(ax + (bx - ax) * k / 10, ay + (by - ay) * k / 10) for k in range(1, 10)]
        corners = [(left + 8, top + 8), (right - 8 - box_w, top + 8), (right - 8 - box_w, bottom - 8 - box_h),
                   (left + 8, bottom - 8 - box_h)]

        def covered(corner: tuple[float, float]) -> int:
            ax, ay = corner
            return sum(ax - 4 <= qx <= ax + box_w + 4 and ay - 4 <= qy <= ay + box_h + 4 for qx, qy in drawn)

        bx, by = min(corners, key=covered)
        draw.rectangle([bx, by, bx + box_w, by + box_h], fill=(255, 255, 255), outline=(150, 150, 150))
        for i, (label, colour) in enumerate(legend):
            y = by + 4 + i * line_h
            draw.line([(bx + 6, y + 7), (bx + 24, y + 7)], fill=colour, width=3)
            draw.text((bx + 30, y), label, fill=(0, 0, 0), font=font)
    title_font = _font(13)
    draw.text(((width - draw.textlength(title, font=title_font)) / 2, 8), title, fill=(0, 0, 0), font=title_font)
    draw.text(((left + right - draw.textlength(xlabel, font=font)) / 2, bottom + 24), xlabel, fill=(0, 0, 0), font=font)
    label_w = int(draw.textlength(ylabel, font=font)) + 4
    strip = Image.new("RGB", (label_w, 16), "white")
    ImageDraw.Draw(strip).text((2, 1), ylabel, fill=(0, 0, 0), font=font)
    strip = strip.rotate(90, expand=True)
    image.paste(strip, (4, max(0, (top + bottom) // 2 - strip.height // 2)))
    return image


def save_charts(images: Sequence[Any], path: Path) -> None:
    """The charts side by side in one PNG."""
    from PIL import Image

    width = sum(im.width for im in images)
    height = max(im.height for im in images)
    sheet = Image.new("RGB", (width, height), "white")
    x = 0
    for im in images:
        sheet.paste(im, (x, 0))
        x += im.width
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path, format="PNG")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        raise SystemExit(_worker(sys.argv[2]))
    raise SystemExit("benchmarks/_common.py is a helper module; run one of the benchmark scripts")
