"""The stages wired together: inputs -> samples -> training -> model file -> predictions / reports.

cli.py calls these functions; they return plain result objects and raise AbhmError subclasses for
anything a user must fix. Nothing here prints; progress goes through ``Progress``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from abhm_cli import __version__, render
from abhm_cli.atomic import atomic_open, check_writable
from abhm_cli.config import Settings, dump_yaml, load_yaml, parse_holdout
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.carmen import read_carmen
from abhm_cli.formats.csv_points import read_points, write_points
from abhm_cli.formats.csv_scans import read_csv_scans
from abhm_cli.formats.detect import detect_format
from abhm_cli.formats.model_npz import load_model, save_model
from abhm_cli.formats.ros import RosOptions, RosStats, is_ros_log, read_ros_scans
from abhm_cli.formats.tiled_model_npz import is_tiled  # hook: tiles (issue 11)
from abhm_cli.keyframes import keyframes  # hook: keyframes (issue 11)
from abhm_cli.model.abhm import ABHM, model_from_arrays, posterior_arrays
from abhm_cli.model.build import hinge_bounds, make_model
from abhm_cli.model.priors import Priors
from abhm_cli.progress import Progress
from abhm_cli.samples import SampleStats, build_samples, count_free, holdout_blocks
from abhm_cli.scan import Samples, Scan
from abhm_cli.tiled_model import TiledModel  # hook: tiles (issue 11)
from abhm_cli.train import Trainer, TrainResult, history_array

if TYPE_CHECKING:
    from abhm_cli.simulate import SimulationSettings


# -- inputs ------------------------------------------------------------------------------------
@dataclass
class InputFile:
    path: Path
    format: str
    sha256: str

    def to_dict(self) -> dict[str, str]:
        return {"name": self.path.name, "path": str(self.path), "format": self.format, "sha256": self.sha256}


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    if path.is_dir():
        for child in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(child.relative_to(path).as_posix().encode())
            with open(child, "rb") as handle:
                for block in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(block)
        return digest.hexdigest()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def describe_inputs(paths: list[Path]) -> list[InputFile]:
    files = []
    for path in paths:
        if not path.exists():
            raise InputError(path, "no such file")
        fmt = "ros" if is_ros_log(path) else detect_format(path)
        files.append(InputFile(path, fmt, sha256_of(path)))
    return files


def ros_options(settings: Settings) -> RosOptions:
    options = RosOptions(**dataclasses.asdict(settings.ros))
    options.validate()
    return options


def iter_scans(inputs: list[InputFile], settings: Settings, ros_stats: RosStats | None = None,
               dropped: dict[str, int] | None = None) -> Iterator[Scan]:
    """Scans of every log, re-indexed 0.. across files: CARMEN / CSV logs in the order given, then
    all ROS logs merged in time; keyframes only with ``settings.keyframes`` (drops counted in ``dropped``)."""
    def sources() -> Iterator[Scan]:
        for item in inputs:
            if item.format == "carmen":
                yield from read_carmen(item.path, settings.input)
            elif item.format == "csv-scans":
                yield from read_csv_scans(item.path)
        ros = [i.path for i in inputs if i.format == "ros"]
        if ros:
            yield from read_ros_scans(ros, ros_options(settings), ros_stats)

    for index, scan in enumerate(keyframes(sources(), settings.keyframes, dropped)):  # hook: keyframes (issue 11)
        scan.index = index
        yield scan


def load_samples(inputs: list[InputFile], settings: Settings, stats: SampleStats) -> Samples:
    """Labelled samples from every input: scans are sampled, labelled-point files taken as they are."""
    parts = []
    if any(i.format != "csv-points" for i in inputs):
        ros_stats = RosStats()
        dropped: dict[str, int] = {}  # hook: keyframes (issue 11)
        scans = iter_scans(inputs, settings, ros_stats, dropped)
        built = build_samples(scans, settings.samples, stats)
        count_free(built, stats)
        parts.append(built)
        if ros_stats.scan_topic:
            stats.reader = ros_stats.summary()
            stats.scans_skipped = dict(ros_stats.skipped)
            stats.warnings = list(ros_stats.warnings)
        stats.scans_skipped.update(dropped)  # hook: keyframes (issue 11)
    offset = stats.scans_read
    for item in inputs:
        if item.format == "csv-points":
            points = read_points(item.path)
            points.scan = points.scan + offset
            offset = int(points.scan.max()) + 1 if len(points) else offset
            stats.occupied_points += int(points.occupied.sum())
            stats.free_points += int(len(points) - points.occupied.sum())
            stats.sources[item.path.name] = len(points)
            parts.append(Samples(points))
    samples = Samples.concatenate(parts)
    if len(samples) == 0:
        names = ", ".join(i.path.name for i in inputs)
        raise InputError(inputs[0].path if len(inputs) == 1 else names, f"no usable scans ({stats.summary()})")
    return samples


# -- build -------------------------------------------------------------------------------------
MODEL_FILE = "model.npz"
CHECKPOINT_FILE = "checkpoint.pt"
CONFIG_FILE = "config.yaml"
ELBO_FILE = "elbo.csv"
ELBO_IMAGE = "elbo.png"
STATE_FILE = "build.json"


@dataclass
class BuildResult:
    out_dir: Path
    model_path: Path
    samples: int
    train_samples: int
    held_out_scans: int
    hinges: int
    train: TrainResult
    seconds: float
    sample_stats: SampleStats
    files: list[Path] = field(default_factory=list)


def stored_settings(out_dir: Path) -> dict[str, Any] | None:
    path = out_dir / CONFIG_FILE
    return load_yaml(path) if path.exists() else None


def build(paths: list[Path], out_dir: Path, settings: Settings, *, force: bool = False, resume: bool = False,
          progress: Progress | None = None) -> BuildResult:
    started = time.monotonic()
    model_path = out_dir / MODEL_FILE
    checkpoint = out_dir / CHECKPOINT_FILE
    if resume and not checkpoint.exists():
        raise UsageError(checkpoint, "no checkpoint to resume from")
    if not resume and not force and out_dir.exists() and any(out_dir.iterdir()):
        raise UsageError(out_dir, "output directory is not empty (use --force to overwrite, --resume to continue)")
    inputs = describe_inputs(paths)
    if resume:
        _check_same_inputs(out_dir, inputs)
    stats = SampleStats()
    samples = load_samples(inputs, settings, stats)

    holdout = parse_holdout(settings.holdout.spec)
    held = np.zeros(0, dtype=np.int64)
    if holdout is not None:
        held = holdout_blocks(samples.scan_indices(), holdout[0], holdout[1], settings.train.seed)
    train = samples.without_scans(held)

    if force and not resume and out_dir.exists():
        for name in (MODEL_FILE, CHECKPOINT_FILE, ELBO_FILE, ELBO_IMAGE, STATE_FILE):
            (out_dir / name).unlink(missing_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_open(out_dir / CONFIG_FILE) as handle:
        handle.write(dump_yaml(settings))
    with atomic_open(out_dir / STATE_FILE) as handle:
        json.dump({"inputs": [i.to_dict() for i in inputs]}, handle, indent=2)

    extent = train.extent_points()
    bounds = hinge_bounds(extent, settings.model.bounds_margin)
    torch.manual_seed(settings.train.seed)
    model = make_model(bounds, settings.model, train.occupied_fraction, settings.train.seed)
    trainer = Trainer(model, train, settings.train, checkpoint)
    if progress:
        progress.total = settings.train.iterations
    result = trainer.train(progress, resume=resume)

    elbo = history_array(result.history)
    with atomic_open(out_dir / ELBO_FILE) as handle:
        handle.write("step,elbo_per_point,nll_per_point,kl_per_point\n")
        for row in elbo:
            handle.write(f"{int(row[0])},{row[1]:.6g},{row[2]:.6g},{row[3]:.6g}\n")
    if len(elbo) > 1:
        render.save_image(render.line_plot(elbo[:, 0], elbo[:, 1], "ELBO per training point", "step", "ELBO / N"),
                          out_dir / ELBO_IMAGE)
    data_bounds = hinge_bounds(extent, 0.0)
    meta = {
        "abhm_version": __version__,
        "settings": settings.to_dict(),
        "priors": model.priors.to_dict(),
        "radius": model.radius,
        "bounds": list(bounds),
        "data_bounds": list(data_bounds),
        "inputs": [i.to_dict() for i in inputs],
        "seed": settings.train.seed,
        "holdout": {"spec": settings.holdout.spec, "scans": int(held.shape[0])},
        "model": {
            "hinges": model.hinges,
            "kernels_per_hinge": model.kernels_per_hinge,
            "aggregated": model.aggregated,
            "learn_positions": model.learn_positions,
            "learn_lengthscales": model.learn_lengthscales,
        },
        "training": {
            "steps": result.steps,
            "seconds": round(result.seconds, 3),
            "resumed_from": result.resumed_from,
            "samples": len(samples),
            "train_samples": len(train),
            "occupied": train.occupied,
            "free": len(train) - train.occupied,
            "final_elbo_per_point": float(elbo[-1, 1]) if len(elbo) else None,
            "sample_stats": stats.to_dict(),
        },
    }
    arrays = posterior_arrays(model)
    arrays["held_out_scans"] = held
    arrays["elbo"] = elbo
    save_model(model_path, arrays, meta)
    files = [model_path, out_dir / CONFIG_FILE, out_dir / ELBO_FILE, checkpoint]
    return BuildResult(out_dir, model_path, len(samples), len(train), int(held.shape[0]), model.hinges,
                       result, time.monotonic() - started, stats, files)


def _check_same_inputs(out_dir: Path, inputs: list[InputFile]) -> None:
    state = out_dir / STATE_FILE
    if not state.exists():
        return
    stored = json.loads(state.read_text())["inputs"]
    if [s["sha256"] for s in stored] != [i.sha256 for i in inputs]:
        raise UsageError(out_dir, "--resume with different input files than the interrupted build")


# -- samples -----------------------------------------------------------------------------------
def write_samples(paths: list[Path], out: Path, settings: Settings, *, force: bool = False) -> SampleStats:
    check_writable(out, force)
    stats = SampleStats()
    samples = load_samples(describe_inputs(paths), settings, stats)
    write_points(out, samples.materialise(settings.train.seed))
    return stats


# -- loading a model ---------------------------------------------------------------------------
@dataclass
class LoadedModel:
    path: Path
    model: ABHM
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def held_out_scans(self) -> np.ndarray:
        return self.arrays.get("held_out_scans", np.zeros(0, dtype=np.int64))

    @property
    def settings(self) -> Settings:
        return Settings.from_dict(self.meta["settings"], source=str(self.path))


def open_model(path: Path) -> LoadedModel:
    if is_tiled(path):  # hook: tiles (issue 11): a TiledModel answers what predict / evaluate ask of an ABHM
        tiled = TiledModel(path)
        return LoadedModel(path, tiled, tiled.meta, {"held_out_scans": tiled.held_out_scans()})  # type: ignore[arg-type]
    arrays, meta = load_model(path)
    try:
        priors = Priors(**meta["priors"])
        info = meta["model"]
        model = model_from_arrays(arrays, priors, float(meta["radius"]), aggregated=bool(info["aggregated"]),
                                  learn_positions=bool(info["learn_positions"]),
                                  learn_lengthscales=bool(info["learn_lengthscales"]))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise InputError(path, f"corrupt model: {exc}") from None
    return LoadedModel(path, model, meta, arrays)


# -- simulate ----------------------------------------------------------------------------------
LOG_FORMATS = ("carmen", "csv", "ros1", "ros2-sqlite3", "ros2-mcap", "mcap", "mcap-ros1")
SUFFIX_FORMATS = {".log": "carmen", ".clf": "carmen", ".carmen": "carmen", ".csv": "csv", ".bag": "ros1",
                  ".mcap": "mcap"}


def truth_path_for(log: Path) -> Path:
    return log.with_name(f"{log.stem}_truth.npz")


def simulate_log(out: Path, settings: "SimulationSettings", *, log_format: str | None = None,
                 message: str = "laserscan", force: bool = False) -> list[Path]:
    """Simulate and write the log as ``log_format`` (default from the suffix; a name without one is a
    rosbag2 directory with MCAP storage) plus the ground truth beside it."""
    from abhm_cli.formats.carmen import write_carmen
    from abhm_cli.formats.csv_scans import write_csv_scans
    from abhm_cli.formats.ground_truth import save_ground_truth
    from abhm_cli.formats.ros_write import write_ros_log
    from abhm_cli.simulate import SimulationStream  # hook: tiles (issue 11): scans streamed out, memory bounded

    fmt = log_format or SUFFIX_FORMATS.get(out.suffix.lower()) or ("ros2-mcap" if not out.suffix else None)
    if fmt is None:
        raise UsageError(out, f"cannot tell the log format from {out.suffix!r}; use --format")
    if message != "laserscan" and fmt in ("carmen", "csv"):
        raise UsageError(out, f"--message {message} needs a ROS format, not {fmt}")
    truth_file = truth_path_for(out)
    truth_image = truth_file.with_suffix(".png")
    for path in (out, truth_file, truth_image):
        check_writable(path, force)
    settings.validate()
    sim = SimulationStream(settings)  # hook: tiles (issue 11)
    if out.is_dir() and force:
        shutil.rmtree(out)
    if fmt == "carmen":
        write_carmen(out, iter(sim), kind="ROBOTLASER1")
    elif fmt == "csv":
        write_csv_scans(out, iter(sim))
    else:
        write_ros_log(out, iter(sim), container=fmt, message=message)
    truth = sim.truth()
    save_ground_truth(truth_file, truth)
    render.save_image(render.grey_image(truth.occupied.astype(np.float64)), truth_image)
    return [out, truth_file, truth_image]


# -- inspect -----------------------------------------------------------------------------------
def inspect(paths: list[Path], settings: Settings) -> dict[str, Any]:
    """What ``build`` would read: the ROS report of abhm_cli.inspect for ROS logs, a scan summary
    for CARMEN / CSV logs and the point counts of labelled-point files."""
    from abhm_cli.inspect import inspect_logs

    inputs = describe_inputs(paths)
    report: dict[str, Any] = {"files": []}
    ros = [i.path for i in inputs if i.format == "ros"]
    if ros:
        report["ros"] = inspect_logs(ros, ros_options(settings))
    for item in inputs:
        if item.format == "ros":
            continue
        entry: dict[str, Any] = {"path": str(item.path), "format": item.format}
        if item.format == "csv-points":
            points = read_points(item.path)
            entry.update(points=len(points), occupied=int(points.occupied.sum()), groups=int(np.unique(points.t).size))
        else:
            entry.update(_scan_summary(iter_scans([item], settings)))
        report["files"].append(entry)
    return report


def _scan_summary(scans: Iterator[Scan]) -> dict[str, Any]:
    count, beams, t, finite = 0, set(), [np.inf, -np.inf], [np.inf, -np.inf]
    angles = [np.inf, -np.inf]
    for scan in scans:
        count += 1
        beams.add(int(scan.ranges.shape[0]))
        t = [min(t[0], scan.t), max(t[1], scan.t)]
        ok = scan.ranges[np.isfinite(scan.ranges) & (scan.ranges > 0)]
        if ok.size:
            finite = [min(finite[0], float(ok.min())), max(finite[1], float(ok.max()))]
        if scan.angles.size:
            angles = [min(angles[0], float(scan.angles.min())), max(angles[1], float(scan.angles.max()))]
    warnings = [] if count else ["no scans: build would have nothing to map"]
    return {
        "scans": count, "beams_per_scan": sorted(beams), "time_span": t if count else None,
        "range_min_max": finite if np.isfinite(finite[0]) else None,
        "angle_min_max_deg": [float(np.degrees(a)) for a in angles] if count and np.isfinite(angles[0]) else None,
        "warnings": warnings,
    }


def format_inspection(report: dict[str, Any]) -> str:
    from abhm_cli.inspect import format_inspect

    lines: list[str] = []
    for entry in report["files"]:
        lines.append(f"{entry['path']} ({entry['format']})")
        for key, value in entry.items():
            if key not in ("path", "format", "warnings"):
                lines.append(f"  {key}: {value}")
        for warning in entry.get("warnings", []):
            lines.append(f"  warning: {warning}")
        lines.append("")
    if "ros" in report:
        lines.append(format_inspect(report["ros"]))
    return "\n".join(lines).rstrip() + "\n"
