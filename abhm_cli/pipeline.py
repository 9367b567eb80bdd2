"""The build orchestrated: inputs (inputs.py) -> samples -> training -> model file, with its output
directory, lock, resume and state; also the samples command and the simulator's log writer.

Opening a model is model_file.py, querying it predict.py, scoring it evaluate.py, inspecting logs
inspection.py. cli.py calls these functions; they return plain result objects and raise AbhmError subclasses for
anything a user must fix. Nothing here prints; progress goes through ``Progress``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO, TypeVar

import numpy as np
import torch

from abhm_cli import __version__, charts, interrupts, render
from abhm_cli.atomic import (OutputSet, atomic_open, check_writable, claimed, is_temporary, make_directories,
                             remove_directories, remove_regular_file)
from abhm_cli.config import Settings, changed_settings, dump_yaml, load_yaml, parse_holdout
from abhm_cli.errors import InputError, OutputError, TrainingInterrupted, UsageError
from abhm_cli.formats.csv_points import write_points
from abhm_cli.formats.checkpoint import OLD_FORMAT as OLD_CHECKPOINT_FORMAT
from abhm_cli.formats.model_meta import Holdout, ModelMeta, ModelShape, ObservationSummary, StoredInput, TrainingRecord
from abhm_cli.formats.model_npz import check_model, save_model
from abhm_cli.model.abhm import posterior_arrays
from abhm_cli.model.build import ISOLATED, hinge_bounds, make_model, plan_hinges
from abhm_cli.observation import observe_samples
from abhm_cli.progress import Progress
from abhm_cli.samples import SampleStats, holdout_blocks
from abhm_cli.scan import Samples
from abhm_cli.inputs import (InputFile, ReadScope, check_coordinates, check_holdout, describe_inputs, load_samples,
                             scope_of, sha256_of)
from abhm_cli.locking import directory_lock, is_lock_file
from abhm_cli.trajectory import PoseRecord
from abhm_cli.train import Trainer, TrainingDiverged, TrainResult, history_array, likely_setting

if TYPE_CHECKING:
    from abhm_cli.simulate import SimulationSettings

T = TypeVar("T")


# -- build -------------------------------------------------------------------------------------
MODEL_FILE = "model.npz"
CHECKPOINT_FILE = "checkpoint.npz"
OLD_CHECKPOINT_FILE = "checkpoint.pt"   # the torch pickles of earlier abhm: refused, never loaded
CONFIG_FILE = "config.yaml"
ELBO_FILE = "elbo.csv"
ELBO_IMAGE = "elbo.png"
STATE_FILE = "build.json"
POSES_FILE = "poses.tum"   # the pose of every scan used, for evo (formats/tum.md)
BUILD_FILES = (CONFIG_FILE, STATE_FILE, CHECKPOINT_FILE, ELBO_FILE, ELBO_IMAGE, POSES_FILE, MODEL_FILE)
# What --resume may change: how long to train and how, not what is trained.
# The observation record, the frame of CARMEN / CSV logs and the map settings do not change the
# posterior: they may change too.
RESUMABLE = ("train.iterations", "train.threads", "train.checkpoint_every", "observation.resolution",
             "input.frame_id", "map.occupied_thresh", "map.free_thresh", "map.min_observed_fraction",
             "map.max_variance")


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
    poses_written: int = 0   # rows of DIR/poses.tum
    frame_id: str = ""
    observation: dict[str, Any] = field(default_factory=dict)   # the record's summary, as in the model

    def summary(self) -> dict[str, Any]:
        """What ``build --json`` prints."""
        return {"model": str(self.model_path), "out_dir": str(self.out_dir), "files": [str(p) for p in self.files],
                "frame_id": self.frame_id, "samples": self.samples, "train_samples": self.train_samples,
                "held_out_scans": self.held_out_scans, "hinges": self.hinges, "steps": self.train.steps,
                "resumed_from": self.train.resumed_from, "training_seconds": round(self.train.seconds, 3),
                "seconds": round(self.seconds, 3), "observation": self.observation,
                "poses_written": self.poses_written,
                "input": self.sample_stats.to_dict(), "warnings": list(self.sample_stats.warnings)}


def stored_settings(out_dir: Path) -> dict[str, Any] | None:
    path = out_dir / CONFIG_FILE
    return load_yaml(path) if path.exists() else None


def resume_settings(out_dir: Path, given: Settings, resumable: tuple[str, ...] = RESUMABLE) -> Settings:
    """The settings a ``--resume`` continues with: the stored ones, with ``resumable`` (default
    ``RESUMABLE``) taken from ``given`` (the command line, environment and --config resolved over the
    stored settings). Anything else that differs is refused: a resumed posterior must be the one the
    build started."""
    config = out_dir / CONFIG_FILE
    if not config.exists():
        if not any((out_dir / name).exists() for name in (STATE_FILE, CHECKPOINT_FILE, OLD_CHECKPOINT_FILE)):
            raise UsageError(out_dir, "no build to resume (none was started here, or it was stopped before it "
                                      "wrote anything); run the build without --resume")
        raise UsageError(config, "missing: --resume continues with the stored settings and cannot without "
                                 "them; start over with --force")
    stored = Settings.from_dict(load_yaml(config), source=str(config))
    state = _read_state(out_dir)
    if state is None:
        raise UsageError(out_dir / STATE_FILE, "missing: --resume checks the inputs against it and cannot "
                                               "without it; start over with --force")
    if "settings" in state:
        recorded = Settings.from_dict(state["settings"], source=str(out_dir / STATE_FILE))
        edited = [c for c in changed_settings(recorded, stored) if c[0] not in resumable]
        if edited:
            raise UsageError(config, f"was edited after the build started ({edited[0][0]}: {edited[0][1]!r} -> "
                                     f"{edited[0][2]!r}); restore it, or start over with --force")
    changed = [c for c in changed_settings(stored, given) if c[0] not in resumable]
    if changed:
        name, old, new = changed[0]
        more = f" (and {len(changed) - 1} more)" if len(changed) > 1 else ""
        raise UsageError(out_dir, f"--resume keeps the build's settings, but {name} would change from {old!r} to "
                                  f"{new!r}{more}; drop it (only {', '.join(resumable)} may change) or start over "
                                  f"with --force")
    for name in resumable:
        section, key = name.split(".")
        setattr(getattr(stored, section), key, getattr(getattr(given, section), key))
    stored.validate(str(config))
    return stored


def make_build_directory(path: Path) -> list[Path]:
    """Create ``path`` (and its parents); the directories this call made, deepest first."""
    if path.exists() and not path.is_dir():
        raise UsageError(path, "exists and is not a directory")
    return make_directories(path)


def build(paths: list[Path], out_dir: Path, settings: Settings, *, force: bool = False, resume: bool = False,
          progress: Progress | None = None) -> BuildResult:
    """Train a model from ``paths`` into ``out_dir`` (see the README for what it holds).

    The directory is locked for the run (a second build into it is refused). A build that fails
    leaves the directory as it found it (less an older build's files, with --force); one that is
    interrupted leaves its settings and last checkpoint, which ``--resume`` continues.
    """
    return locked_build(out_dir, settings, force=force, resume=resume, own=(*BUILD_FILES, OLD_CHECKPOINT_FILE),
                        body=lambda: _build(paths, out_dir, settings, force=force, resume=resume, progress=progress))


def locked_build(out_dir: Path, settings: Settings, *, force: bool, resume: bool, own: tuple[str, ...],
                 body: Callable[[], T]) -> T:
    """What every build (untiled or tiled) runs inside: ``--resume`` and ``--force`` exclusive, the
    settings checked before any input is read, the directory made and locked, the temporaries of a
    killed run beside the files ``own`` names removed; when ``body`` fails, the directories this call
    made are removed again (only if empty: what this run made and nothing else)."""
    if resume and force:
        raise UsageError(out_dir, "--resume and --force exclude each other (continue, or start over)")
    settings.validate()
    created: list[Path] = []
    try:
        with interrupts.deferred():  # a signal now still removes the directories this call made
            created.extend(make_build_directory(out_dir))
        with directory_lock(out_dir):
            for name in own:
                check_writable(out_dir / name, force=True)  # a special file is refused; stale temporaries go
            return body()
    except BaseException:
        remove_directories(created)
        raise


def own_files(out_dir: Path) -> list[Path]:
    return [p for p in out_dir.iterdir() if not is_lock_file(p.name) and not is_temporary(p.name)]


def _build(paths: list[Path], out_dir: Path, settings: Settings, *, force: bool, resume: bool,
           progress: Progress | None) -> BuildResult:
    started = time.monotonic()
    model_path = out_dir / MODEL_FILE
    checkpoint = out_dir / CHECKPOINT_FILE
    if resume:
        settings = resume_settings(out_dir, settings)
        if not checkpoint.exists() and (out_dir / OLD_CHECKPOINT_FILE).exists():
            raise InputError(out_dir / OLD_CHECKPOINT_FILE, OLD_CHECKPOINT_FORMAT)
    elif not force and own_files(out_dir):
        if (out_dir / CONFIG_FILE).exists() and not model_path.exists():
            raise UsageError(out_dir, "holds an unfinished build (no model.npz yet): continue it with --resume, "
                                      "or start over with --force")
        raise UsageError(out_dir, "output directory is not empty (use --force to overwrite, --resume to continue)")
    inputs = describe_inputs(paths)
    scope = scope_of(inputs, settings)
    if resume:
        check_same_inputs(out_dir, inputs, scope)
    stats = SampleStats()
    poses = PoseRecord()
    samples = load_samples(inputs, settings, stats, poses, scope, progress=progress)
    check_coordinates(samples, inputs)

    holdout = parse_holdout(settings.holdout.spec)
    held = np.zeros(0, dtype=np.int64)
    if holdout is not None:
        scans = int(np.unique(samples.scan_indices()).shape[0])
        check_holdout(inputs, settings.holdout.spec, holdout[1], scans)
        held = holdout_blocks(samples.scan_indices(), holdout[0], holdout[1], settings.train.seed)
    train = samples.without_scans(held)

    written = False
    try:
        if not resume:
            for name in (*BUILD_FILES, OLD_CHECKPOINT_FILE):  # only abhm's own files, never the rest
                remove_regular_file(out_dir / name)
            with atomic_open(out_dir / CONFIG_FILE) as handle:
                handle.write(dump_yaml(settings))
            written = True
            state: dict[str, Any] = {"inputs": [i.to_dict() for i in inputs], "settings": settings.to_dict()}
            if scope.poses is not None:
                state["poses"] = {"path": str(scope.poses.path), "sha256": sha256_of(scope.poses.path)}
            with atomic_open(out_dir / STATE_FILE) as handle:
                json.dump(state, handle, indent=2)
        return _train_and_save(out_dir, inputs, settings, samples, train, held, stats, resume, progress, started,
                               poses)
    except TrainingInterrupted:
        raise  # the settings and the last checkpoint stay: --resume continues
    except KeyboardInterrupt:
        if written or resume:
            raise TrainingInterrupted(None, out_dir / CHECKPOINT_FILE) from None
        raise
    except OutputError as exc:
        if (written or resume) and (out_dir / CHECKPOINT_FILE).exists():
            # The training state is sound, only an output could not be written (a full disk):
            # keep it, so that --resume finishes without training again.
            raise OutputError(exc.path, f"{exc.message}; the training state is kept: make room and continue "
                                        "with --resume") from None
        _remove_build_files(out_dir, written)
        raise
    except BaseException:
        _remove_build_files(out_dir, written)
        raise


def _remove_build_files(out_dir: Path, written: bool) -> None:
    """What a fresh build that failed leaves: nothing of its own."""
    if written:
        for name in BUILD_FILES:
            remove_regular_file(out_dir / name)


def _train_and_save(out_dir: Path, inputs: list[InputFile], settings: Settings, samples: Samples, train: Samples,
                    held: np.ndarray, stats: SampleStats, resume: bool, progress: Progress | None,
                    started: float, poses: PoseRecord) -> BuildResult:
    model_path = out_dir / MODEL_FILE
    checkpoint = out_dir / CHECKPOINT_FILE
    extent = train.extent_points()
    bounds = hinge_bounds(extent, settings.model.bounds_margin)
    torch.manual_seed(settings.train.seed)
    plan = plan_hinges(train, bounds, settings.model, settings.train.seed)
    stray = plan.isolated()
    if stray.shape[0]:
        stats.warnings.append(f"{stray.shape[0]} samples lie far from all others (no other within "
                              f"{ISOLATED:g}-{2 * ISOLATED:g} m, e.g. near ({stray[0, 0]:.4g}, {stray[0, 1]:.4g})): "
                              f"a bad pose or point, or stray long beams; they cost {stray.shape[0]} hinges")
    model = make_model(plan, settings.model, train.occupied_fraction)
    trainer = Trainer(model, train, settings.train, checkpoint)
    if progress:
        progress.total = trainer.iterations
    result = trainer.train(progress, resume=resume)

    elbo = history_array(result.history)
    data_bounds = hinge_bounds(extent, 0.0)
    record = observe_samples(train, settings.observation.resolution)
    summary = record.summary()
    meta = ModelMeta(
        abhm_version=__version__, settings=settings.to_dict(), priors=model.priors, radius=model.radius,
        priors_spacing=model.priors_spacing, bounds=bounds, data_bounds=data_bounds,
        inputs=[StoredInput(**i.to_dict()) for i in inputs], seed=settings.train.seed,
        holdout=Holdout(settings.holdout.spec, int(held.shape[0])),
        model=ModelShape(hinges=model.hinges, kernels_per_hinge=model.kernels_per_hinge, aggregated=model.aggregated,
                         learn_positions=model.learn_positions, learn_lengthscales=model.learn_lengthscales),
        training=TrainingRecord(steps=result.steps, seconds=round(result.seconds, 3), resumed_from=result.resumed_from,
                                samples=len(samples), train_samples=len(train), occupied=train.occupied,
                                free=len(train) - train.occupied,
                                final_elbo_per_point=float(elbo[-1, 1]) if len(elbo) else None,
                                sample_stats=stats.to_dict()),
        observation=ObservationSummary.from_dict(summary),
        frame_id=stats.frame_id or settings.input.frame_id,
    )
    arrays = posterior_arrays(model)
    arrays["held_out_scans"] = held
    arrays["elbo"] = elbo
    arrays["observed_runs"] = record.runs
    try:
        check_model(arrays, meta)  # never write a model predict refuses
    except ValueError as exc:
        raise TrainingDiverged(None, f"training ended with a model abhm cannot use ({exc}); "
                                     f"{likely_setting(settings.train)}. No model was written.") from None
    with OutputSet():  # the curve, the poses used and the model appear together
        with atomic_open(out_dir / POSES_FILE) as handle:
            poses_written = poses.write(handle)
        with atomic_open(out_dir / ELBO_FILE) as handle:
            handle.write("step,elbo_per_point,nll_per_point,kl_per_point\n")
            for row in elbo:
                handle.write(f"{int(row[0])},{row[1]:.6g},{row[2]:.6g},{row[3]:.6g}\n")
        if len(elbo) > 1:
            render.save_image(charts.line_plot(elbo[:, 0], elbo[:, 1], "ELBO per training point", "step", "ELBO / N"),
                              out_dir / ELBO_IMAGE)
        save_model(model_path, arrays, meta)
    files = [model_path, out_dir / CONFIG_FILE, out_dir / ELBO_FILE, out_dir / POSES_FILE, checkpoint]
    return BuildResult(out_dir, model_path, len(samples), len(train), int(held.shape[0]), model.hinges,
                       result, time.monotonic() - started, stats, files, poses_written, meta.frame_id or "", summary)


def read_build_json(path: Path, what: str) -> Any:
    """A JSON file a build wrote into its directory (``what`` names it in errors): unreadable or not
    JSON is bad input, exit 3, saying to start over."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise InputError(path, f"corrupt {what} (not the JSON abhm wrote); start over with --force") from None


def _read_state(out_dir: Path) -> dict[str, Any] | None:
    path = out_dir / STATE_FILE
    if not path.exists():
        return None
    state = read_build_json(path, "build state")
    if not isinstance(state, dict) or not isinstance(state.get("inputs"), list) or \
            not all(isinstance(i, dict) and isinstance(i.get("sha256"), str) for i in state["inputs"]):
        raise InputError(path, "corrupt build state (no list of inputs); start over with --force")
    return state


def check_same_inputs(out_dir: Path, inputs: list[InputFile], scope: ReadScope) -> None:
    state = _read_state(out_dir)
    if state is None:
        return
    if [s["sha256"] for s in state["inputs"]] != [i.sha256 for i in inputs]:
        raise UsageError(out_dir, "--resume with different input files than the interrupted build")
    recorded = state.get("poses")
    given = sha256_of(scope.poses.path) if scope.poses is not None else None
    if (recorded.get("sha256") if isinstance(recorded, dict) else None) != given:
        raise UsageError(out_dir, "--resume with a different --poses trajectory than the interrupted build")


# -- samples -----------------------------------------------------------------------------------
def write_samples(paths: list[Path], out: Path | TextIO, settings: Settings, *, force: bool = False,
                  progress: Progress | None = None) -> SampleStats:
    """The labelled samples of ``paths`` as a CSV file, or to an open text stream (``-o -``)."""
    settings.validate()  # every setting is checked before any input is read
    with claimed([out] if isinstance(out, Path) else [], force, "samples"):
        stats = SampleStats()
        samples = load_samples(describe_inputs(paths), settings, stats, progress=progress)
        write_points(out, samples.materialise(settings.train.seed))
    return stats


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
    from abhm_cli.ros import write_ros_log
    from abhm_cli.simulate import SimulationStream  # hook: tiles (issue 11): scans streamed out, memory bounded

    fmt = log_format or SUFFIX_FORMATS.get(out.suffix.lower()) or ("ros2-mcap" if not out.suffix else None)
    if fmt is None:
        raise UsageError(out, f"cannot tell the log format from {out.suffix!r}; use --format")
    if message != "laserscan" and fmt in ("carmen", "csv"):
        raise UsageError(out, f"--message {message} needs a ROS format, not {fmt}")
    truth_file = truth_path_for(out)
    truth_image = truth_file.with_suffix(".png")
    settings.validate(streamed=True)  # hook: tiles (issue 11): the scans are streamed to the log
    directory = fmt in ("ros2-sqlite3", "ros2-mcap")
    if out.exists() and out.is_dir() != directory:
        what = "a directory; a {} log is a file" if out.is_dir() else "a file; a {} log is a directory"
        raise UsageError(out, f"exists and is {what.format(fmt)} (--force replaces only abhm's own outputs)")
    # One set: the log and its ground truth appear together or not at all. Over an existing
    # rosbag2 directory only the bag's own files are replaced (abhm_cli.ros.write).
    with claimed((out, truth_file, truth_image), force, "simulate", label=out), OutputSet():
        sim = SimulationStream(settings)  # hook: tiles (issue 11)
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
