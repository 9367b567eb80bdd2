"""The stages wired together: inputs -> samples -> training -> model file -> predictions / reports.

cli.py calls these functions; they return plain result objects and raise AbhmError subclasses for
anything a user must fix. Nothing here prints; progress goes through ``Progress``.
"""

from __future__ import annotations

import hashlib
import json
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
from abhm_cli.model.abhm import ABHM, model_from_arrays, posterior_arrays
from abhm_cli.model.build import hinge_bounds, make_model
from abhm_cli.model.priors import Priors
from abhm_cli.progress import Progress
from abhm_cli.samples import SampleStats, build_samples, holdout_blocks
from abhm_cli.scan import LabelledPoints, Scan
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
        fmt = detect_format(path)
        files.append(InputFile(path, fmt, sha256_of(path)))
    return files


def iter_scans(inputs: list[InputFile], settings: Settings) -> Iterator[Scan]:
    """Scans of every scan log in order, re-indexed 0.. across files."""
    index = 0
    for item in inputs:
        if item.format == "carmen":
            scans = read_carmen(item.path, settings.input)
        elif item.format == "csv-scans":
            scans = read_csv_scans(item.path)
        else:
            continue
        for scan in scans:
            scan.index = index
            index += 1
            yield scan


def load_samples(inputs: list[InputFile], settings: Settings, stats: SampleStats) -> LabelledPoints:
    """Labelled samples from every input: scans are sampled, labelled-point files taken as they are."""
    parts = []
    if any(i.format != "csv-points" for i in inputs):
        parts.append(build_samples(iter_scans(inputs, settings), settings.samples, settings.train.seed, stats))
    offset = stats.scans_read
    for item in inputs:
        if item.format == "csv-points":
            points = read_points(item.path)
            points.scan = points.scan + offset
            offset = int(points.scan.max()) + 1 if len(points) else offset
            parts.append(points)
            stats.occupied_points += int(points.occupied.sum())
            stats.free_points += int(len(points) - points.occupied.sum())
            stats.sources[item.path.name] = len(points)
    points = LabelledPoints.concatenate(parts)
    if len(points) == 0:
        names = ", ".join(i.path.name for i in inputs)
        raise InputError(inputs[0].path if len(inputs) == 1 else names, f"no usable scans ({stats.summary()})")
    return points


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
    points = load_samples(inputs, settings, stats)

    holdout = parse_holdout(settings.holdout.spec)
    held = np.zeros(0, dtype=np.int64)
    if holdout is not None:
        held = holdout_blocks(points.scan, holdout[0], holdout[1], settings.train.seed)
    train_points = points.select(~np.isin(points.scan, held))

    if force and not resume and out_dir.exists():
        for name in (MODEL_FILE, CHECKPOINT_FILE, ELBO_FILE, ELBO_IMAGE, STATE_FILE):
            (out_dir / name).unlink(missing_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_open(out_dir / CONFIG_FILE) as handle:
        handle.write(dump_yaml(settings))
    with atomic_open(out_dir / STATE_FILE) as handle:
        json.dump({"inputs": [i.to_dict() for i in inputs]}, handle, indent=2)

    bounds = hinge_bounds(train_points.xy, settings.model.bounds_margin)
    torch.manual_seed(settings.train.seed)
    model = make_model(bounds, settings.model, float(train_points.occupied.mean()), settings.train.seed)
    trainer = Trainer(model, train_points, settings.train, checkpoint)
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
    data_bounds = hinge_bounds(train_points.xy, 0.0)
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
            "samples": len(points),
            "train_samples": len(train_points),
            "occupied": int(train_points.occupied.sum()),
            "free": int(len(train_points) - train_points.occupied.sum()),
            "final_elbo_per_point": float(elbo[-1, 1]) if len(elbo) else None,
            "sample_stats": stats.to_dict(),
        },
    }
    arrays = posterior_arrays(model)
    arrays["held_out_scans"] = held
    arrays["elbo"] = elbo
    save_model(model_path, arrays, meta)
    files = [model_path, out_dir / CONFIG_FILE, out_dir / ELBO_FILE, checkpoint]
    return BuildResult(out_dir, model_path, len(points), len(train_points), int(held.shape[0]), model.hinges,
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
    points = load_samples(describe_inputs(paths), settings, stats)
    write_points(out, points)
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
SIMULATED_FORMATS = {".log": "carmen", ".clf": "carmen", ".carmen": "carmen", ".csv": "csv"}


def truth_path_for(log: Path) -> Path:
    return log.with_name(f"{log.stem}_truth.npz")


def simulate_log(out: Path, settings: "SimulationSettings", *, log_format: str | None = None,
                 force: bool = False) -> list[Path]:
    from abhm_cli.formats.carmen import write_carmen
    from abhm_cli.formats.csv_scans import write_csv_scans
    from abhm_cli.formats.ground_truth import save_ground_truth
    from abhm_cli.simulate import simulate

    fmt = log_format or SIMULATED_FORMATS.get(out.suffix.lower())
    if fmt is None:
        raise UsageError(out, f"cannot tell the log format from {out.suffix!r}; use --format or a .log/.csv name")
    truth_file = truth_path_for(out)
    truth_image = truth_file.with_suffix(".png")
    for path in (out, truth_file, truth_image):
        check_writable(path, force)
    settings.validate()
    sim = simulate(settings)
    if fmt == "carmen":
        write_carmen(out, sim.scans, kind="ROBOTLASER1")
    else:
        write_csv_scans(out, sim.scans)
    save_ground_truth(truth_file, sim.truth)
    render.save_image(render.grey_image(sim.truth.occupied.astype(np.float64)), truth_image)
    return [out, truth_file, truth_image]
