"""The ``abhm`` command line: parse options, call the pipeline, map errors to exit codes.

Exit codes: 0 ok, 1 other failure, 2 usage error, 3 bad input, 130 interrupted (checkpoint written).
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import math
import os
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from abhm_cli import __version__, interrupts
from abhm_cli.config import InputSettings, RosSettings
from abhm_cli.errors import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE, AbhmError, TrainingInterrupted, UsageError


def _fail(message: str, code: int) -> None:
    click.echo(f"Error: {message}", err=True)
    sys.exit(code)


def _interrupted() -> None:
    interrupts.exiting()  # a second Ctrl-C while we leave changes nothing
    _fail("interrupted", EXIT_INTERRUPTED)


def handle_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """One place that turns exceptions into a one-line message and a documented exit code."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except TrainingInterrupted as exc:
            interrupts.exiting()
            click.echo(exc.line(), err=True)
            sys.exit(exc.exit_code)
        except AbhmError as exc:
            _fail(exc.line(), exc.exit_code)
        except KeyboardInterrupt:
            _interrupted()
        except click.ClickException as exc:  # e.g. click.BadParameter raised inside a command: usage
            _fail(exc.format_message(), exc.exit_code if exc.exit_code != 1 else EXIT_USAGE)
        except MemoryError:
            _fail("out of memory (set ABHM_MEMORY_LIMIT to what this machine can spare, or reduce the "
                  "problem: coarser resolution, smaller bounds)", EXIT_FAILURE)
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                what = "the disk is full (no space left on device)"
            elif isinstance(exc, PermissionError):
                what = "permission denied"
            else:
                what = exc.strerror or str(exc)
            _fail(f"{where}{what}", EXIT_FAILURE)
        except Exception as exc:  # noqa: BLE001 - the last line of defence against tracebacks
            if os.environ.get("ABHM_DEBUG"):
                raise
            _fail(f"internal error: {exc.__class__.__name__}: {exc} (set ABHM_DEBUG=1 for a traceback)", EXIT_FAILURE)

    return wrapper


class AbhmGroup(click.Group):
    """The command group: the SIGINT policy of abhm_cli.interrupts for the whole run, and a Ctrl-C
    outside a command's own handling (while click parses) still exits 130, never by the signal."""

    def main(self, *args: Any, **kwargs: Any) -> Any:
        with interrupts.installed():
            try:
                return super().main(*args, **kwargs)
            except KeyboardInterrupt:
                _interrupted()

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            _interrupted()


def _info(message: str) -> None:
    click.echo(message, err=True)


def _report_input(stats: Any) -> None:
    if stats.reader:
        _info(f"read: {stats.reader}")
    for warning in stats.warnings:
        _info(f"Warning: {warning}")
    _info(f"input: {stats.summary()}")


def _floats(text: str | None, option: str) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise UsageError(option, f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise UsageError(option, f"expected finite numbers, got {text!r}")
    return values


def _bounds(text: str | None) -> tuple[float, float, float, float] | None:
    values = _floats(text, "--bounds")
    if values is None:
        return None
    if len(values) != 4 or values[0] >= values[2] or values[1] >= values[3]:
        raise UsageError("--bounds", f"expected XMIN,YMIN,XMAX,YMAX with XMIN < XMAX and YMIN < YMAX, got {text!r}")
    return values[0], values[1], values[2], values[3]


input_files = click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))

def _reader_option(section: type, setting: dataclasses.Field[Any]) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """The flag of one reading setting: its name with dashes, its type, choices and help text."""
    kind = typing.get_type_hints(section)[setting.name]
    name, text = "--" + setting.name.replace("_", "-"), setting.metadata["help"]
    more = {"metavar": setting.metadata["metavar"]} if "metavar" in setting.metadata else {}
    if kind is bool:
        return click.option(name, is_flag=True, default=None, help=text)
    if "choices" in setting.metadata:
        return click.option(name, type=click.Choice(list(setting.metadata["choices"])), help=text)
    if typing.get_origin(kind) is list:  # repeatable, each also a comma list; not given: None
        return click.option(name, multiple=True, help=text, **more,
                            callback=lambda _ctx, _param, given: [v for g in given for v in g.split(",") if v] or None)
    return click.option(name, type=float if kind is float else str, help=text, **more)


# The settings of reading logs that are flags of build, samples, evaluate and inspect: the fields of
# these sections that carry help text (config.py), as (section name, field).
READER_SETTINGS = [(name, f) for name, section in (("input", InputSettings), ("ros", RosSettings))
                   for f in dataclasses.fields(section) if "help" in f.metadata]


def ros_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """The reading options (ROS, time window, external poses) of a command."""
    sections = {"input": InputSettings, "ros": RosSettings}
    for name, setting in reversed(READER_SETTINGS):
        command = _reader_option(sections[name], setting)(command)
    return command


def _ros_flags(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Pop the reading options out of a command's keyword arguments as dotted settings."""
    return {f"{name}.{setting.name}": kwargs.pop(setting.name) for name, setting in READER_SETTINGS}


# -- hook: tiles (issue 11) -------------------------------------------------------------------------
from abhm_cli.cli_tiles import TILE_FLAG_NAMES, _build_tiled, _inspect_tiles, _tile_flags, tile_options  # noqa: E402


@click.group(cls=AbhmGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="abhm")
def main() -> None:
    """Continuous occupancy maps from lidar logs with Automorphing Bayesian Hilbert Maps."""
    from abhm_cli.config import unknown_environment

    for warning in unknown_environment():
        _info(f"Warning: {warning}")


# The command-line flag of each dotted setting, to name it in messages as the user wrote it.
FLAG_NAMES = {
    "samples.max_range": "--max-range", "train.seed": "--seed", "model.hinge_spacing": "--hinge-spacing",
    "train.iterations": "--iterations", "holdout.spec": "--holdout", "model.placement": "--placement",
    "model.aggregation_lengthscales": "--aggregate", "train.batch_size": "--batch-size", "train.threads": "--threads",
    "samples.free_per_metre": "--free-per-metre",
    **{f"{name}.{f.name}": "--" + f.name.replace("_", "-") for name, f in READER_SETTINGS},
    **TILE_FLAG_NAMES,  # hook: tiles (issue 11)
}


def _settings(config: Path | None, flags: dict[str, Any], base: dict[str, Any] | None = None) -> Any:
    from abhm_cli.config import resolve_settings

    return resolve_settings(config, flags, base=base, labels=FLAG_NAMES)


def _sample_flags(max_range: float | None, seed: int | None) -> dict[str, Any]:
    return {"samples.max_range": max_range, "train.seed": seed}


@main.command()
@input_files
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output directory.")
@click.option("--config", type=click.Path(path_type=Path), help="YAML settings file (see examples/).")
@click.option("--hinge-spacing", type=float, help="Metres between hinges at initialisation.")
@click.option("--iterations", type=int, help="SVI steps.")
@click.option("--seed", type=int, help="Seed for samples, split, hinges and training.")
@click.option("--max-range", type=float, help="Beams at or beyond this (m) have no endpoint.")
@click.option("--holdout", help="none, or blocks:PCT:LEN (e.g. blocks:0.1:40, the Intel protocol).")
@click.option("--placement", type=click.Choice(["grid", "mc", "halton", "ghalton", "sobol"]), help="Hinge placement.")
@click.option("--freeze-positions", is_flag=True, default=None, help="Keep hinges where they were placed.")
@click.option("--freeze-lengthscales", is_flag=True, default=None, help="Keep lengthscales at the prior mode.")
@click.option("--aggregate", help="Kernel aggregation: fixed lengthscales per hinge, e.g. 5,1,0.1.")
@click.option("--batch-size", type=int, help="Points per SVI step.")
@click.option("--threads", type=int, help="Torch CPU threads (0: torch's default).")
@click.option("--resume", is_flag=True, help="Continue from DIR/checkpoint.npz.")
@click.option("--force", is_flag=True, help="Overwrite an existing output directory.")
@tile_options  # hook: tiles (issue 11)
@ros_options
@handle_errors
def build(logs: tuple[Path, ...], out_dir: Path, config: Path | None, hinge_spacing: float | None,
          iterations: int | None, seed: int | None, max_range: float | None, holdout: str | None,
          placement: str | None, freeze_positions: bool | None, freeze_lengthscales: bool | None,
          aggregate: str | None, batch_size: int | None, threads: int | None, resume: bool, force: bool,
          **ros: Any) -> None:
    """Train an ABHM map from LOGS into OUT (model.npz, config.yaml, elbo.csv, checkpoint.npz)."""
    from abhm_cli import pipeline
    from abhm_cli.progress import Progress

    flags = {
        **_sample_flags(max_range, seed),
        "model.hinge_spacing": hinge_spacing,
        "train.iterations": iterations,
        "holdout.spec": holdout,
        "model.placement": placement,
        "model.learn_positions": False if freeze_positions else None,
        "model.learn_lengthscales": False if freeze_lengthscales else None,
        "model.aggregation_lengthscales": _floats(aggregate, "--aggregate"),
        "train.batch_size": batch_size,
        "train.threads": threads,
        **_ros_flags(ros),
        **_tile_flags(ros),  # hook: tiles (issue 11)
    }
    base = pipeline.stored_settings(out_dir) if resume else None
    settings = _settings(config, flags, base)
    if settings.tiles.enabled:  # hook: tiles (issue 11)
        return _build_tiled(list(logs), out_dir, settings, force=force, resume=resume)
    result = pipeline.build(list(logs), out_dir, settings, force=force, resume=resume,
                            progress=Progress(settings.train.iterations or 0))
    _report_input(result.sample_stats)
    _info(f"held out {result.held_out_scans} scans; trained on {result.train_samples} of {result.samples} samples "
          f"with {result.hinges} hinges, {result.train.steps} steps in {result.train.seconds:.1f} s"
          + (f" (resumed from step {result.train.resumed_from})" if result.train.resumed_from is not None else ""))
    click.echo(str(result.model_path))


@main.command()
@input_files
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path), help="Output CSV t,x,y,occupied.")
@click.option("--config", type=click.Path(path_type=Path), help="YAML settings file.")
@click.option("--max-range", type=float)
@click.option("--seed", type=int)
@click.option("--free-per-metre", type=float, help="Free samples per metre of beam.")
@click.option("--force", is_flag=True)
@ros_options
@handle_errors
def samples(logs: tuple[Path, ...], out: Path, config: Path | None, max_range: float | None, seed: int | None,
            free_per_metre: float | None, force: bool, **ros: Any) -> None:
    """Write the labelled free/occupied samples that build would train on."""
    from abhm_cli import pipeline

    settings = _settings(config, {**_sample_flags(max_range, seed), "samples.free_per_metre": free_per_metre,
                                  **_ros_flags(ros)})
    stats = pipeline.write_samples(list(logs), out, settings, force=force)
    _report_input(stats)
    click.echo(str(out))


@main.command()
@click.argument("model_path", metavar="MODEL", type=click.Path(path_type=Path))
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Output prefix for rasters, or the output CSV with --points.")
@click.option("--resolution", type=float, default=0.05, show_default=True, help="Metres per cell.")
@click.option("--bounds", help="XMIN,YMIN,XMAX,YMAX (default: the extent of the training data).")
@click.option("--points", "points_file", type=click.Path(path_type=Path), help="CSV x,y of query points.")
@click.option("--nav2-mode", type=click.Choice(["trinary", "scale", "raw"]), default="trinary", show_default=True)
@click.option("--force", is_flag=True)
@handle_errors
def predict(model_path: Path, out: Path, resolution: float, bounds: str | None, points_file: Path | None,
            nav2_mode: str, force: bool) -> None:
    """Occupancy and variance from MODEL: rasters at any resolution, or at the points of a CSV."""
    from abhm_cli import pipeline
    from abhm_cli import predict as prediction
    from abhm_cli.atomic import check_writable
    from abhm_cli.formats.csv_points import read_query_points, write_predictions

    # Options first, before any input is read.
    if not (math.isfinite(resolution) and resolution > 0):
        raise UsageError("--resolution", f"must be a finite number of metres > 0, not {resolution!r}")
    given_bounds = _bounds(bounds)
    if points_file is not None:
        check_writable(out, force)
    loaded = pipeline.open_model(model_path)
    if points_file is not None:
        xy = read_query_points(points_file)
        p, v = prediction.predict_points(loaded.model, xy)
        write_predictions(out, xy, p, v)
        _info(f"{len(xy)} points")
        click.echo(str(out))
        return
    box = given_bounds or tuple(loaded.meta.get("data_bounds", loaded.meta["bounds"]))
    grid = prediction.RasterGrid(box, resolution)  # type: ignore[arg-type]
    outputs = prediction.predict_raster(loaded.model, out, grid, nav2_mode=nav2_mode, force=force)
    _info(f"raster {outputs.shape[1]} x {outputs.shape[0]} cells at {resolution:g} m")
    for path in outputs.files:
        click.echo(str(path))


@main.command()
@click.argument("model_path", metavar="MODEL", type=click.Path(path_type=Path))
@click.argument("logs", nargs=-1, type=click.Path(path_type=Path))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Report directory.")
@click.option("--ground-truth", type=click.Path(path_type=Path), help="Simulator ground truth (.npz) to score against.")
@click.option("--baselines", default="",
              help="Comma-separated baselines trained on the model's training scans and scored on the same points: "
                   "ogm (occupancy grid), hm (Hilbert map), bhm (Bayesian Hilbert map).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the test-point sampling and of the HM / BHM training points.")
@click.option("--ogm-resolution", type=float, default=0.1, show_default=True)
@click.option("--baseline-lengthscale", type=float, default=None,
              help="Fixed kernel lengthscale (m) of hm and bhm. Default: chosen among 0.5, 0.7 and 1 hinge "
                   "spacings by MNLL on held-out blocks of the training scans.")
@click.option("--map-resolution", type=float, default=0.05, show_default=True,
              help="Cell size (m) of the map metrics: wall precision / recall against a counting grid of the "
                   "training scans, IoU and passable doors against a ground truth.")
@click.option("--no-map-metrics", is_flag=True, help="Skip the map metrics (AUC / MNLL only).")
@click.option("--force", is_flag=True)
@ros_options
@handle_errors
def evaluate(model_path: Path, logs: tuple[Path, ...], out_dir: Path, ground_truth: Path | None, baselines: str,
             seed: int, ogm_resolution: float, baseline_lengthscale: float | None, map_resolution: float,
             no_map_metrics: bool, force: bool, **ros: Any) -> None:
    """AUC / MNLL / calibration of MODEL on held-out scans, a test log, or a ground truth."""
    from abhm_cli import evaluate as evaluation
    from abhm_cli import pipeline

    options = evaluation.EvaluateOptions(seed=seed, baselines=[b.strip() for b in baselines.split(",") if b.strip()],
                                         ogm_resolution=ogm_resolution, baseline_lengthscale=baseline_lengthscale,
                                         map_resolution=None if no_map_metrics else map_resolution,
                                         ros_overrides=_ros_flags(ros))
    options.validate()  # before any input is read
    loaded = pipeline.open_model(model_path)
    report = evaluation.evaluate(loaded, list(logs), out_dir, ground_truth=ground_truth, options=options, force=force)
    for r in report.data["results"]:
        secs = "" if r["build_seconds"] is None else f"  build {r['build_seconds']:.1f} s"
        _info(f"{r['method']}: AUC {r['auc']:.4f}  MNLL {r['mnll']:.4f}  ECE {r['ece']:.4f}{secs}")
    _report_map(report.data)
    for path in report.files:
        click.echo(str(path))


def _report_map(data: dict[str, Any]) -> None:
    section = data.get("map")
    if section is None:
        return
    if "skipped" in section:
        _info(f"map metrics skipped: {section['skipped']}")
        return
    if "skipped" in section["reference"]:
        _info(f"no wall precision / recall: {section['reference']['skipped']}")
    for r in data["results"]:
        m = r.get("map")
        if m is None:
            continue
        parts = [f"{m['occupied_cells']} occupied cells"]
        if "wall_precision" in m:
            parts.append(f"wall precision {m['wall_precision']:.3f}  recall {m['wall_recall']:.3f}  "
                         f"area {m['area_ratio']:.2f}x")
        if "iou" in m:
            parts.append(f"IoU {m['iou']:.4f}")
        if "doors" in m:
            parts.append(f"doors passable {m['doors_passable']} of {m['doors']}")
        _info(f"{r['method']} map at {section['resolution']:g} m: " + "  ".join(parts))


@main.command()
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Log to write: .log (CARMEN), .csv (CSV scans), .bag (ROS1), .mcap (bare ROS2 MCAP) or a "
                   "name without suffix (rosbag2 directory, MCAP storage); the ground truth goes beside it.")
@click.option("--format", "log_format", type=click.Choice(["carmen", "csv", "ros1", "ros2-sqlite3", "ros2-mcap",
                                                           "mcap", "mcap-ros1"]), help="Default: from the suffix.")
@click.option("--message", type=click.Choice(["laserscan", "pointcloud2"]), default="laserscan", show_default=True,
              help="ROS formats: the scan message type.")
@click.option("--world", type=click.Choice(["rooms", "corridors", "clutter", "warehouse"]), default="rooms", show_default=True)  # hook: tiles (issue 11): warehouse
@click.option("--width", type=float, default=30.0, show_default=True)
@click.option("--height", type=float, default=20.0, show_default=True)
@click.option("--scans", type=int, default=300, show_default=True)
@click.option("--beams", type=int, default=181, show_default=True)
@click.option("--max-range", type=float, default=12.0, show_default=True)
@click.option("--noise", type=float, default=0.01, show_default=True, help="Range noise std dev (m).")
@click.option("--dropout", type=float, default=0.01, show_default=True, help="Probability of a lost beam.")
@click.option("--moving-objects", type=int, default=0, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--force", is_flag=True)
@handle_errors
def simulate(out: Path, log_format: str | None, message: str, world: str, width: float, height: float, scans: int, beams: int,
             max_range: float, noise: float, dropout: float, moving_objects: int, seed: int, force: bool) -> None:
    """A seeded procedural world, a robot path and ray-cast lidar, written as a log plus ground truth."""
    from abhm_cli import pipeline
    from abhm_cli.simulate import SimulationSettings

    settings = SimulationSettings(world=world, width=width, height=height, scans=scans, beams=beams,
                                  max_range=max_range, range_noise=noise, dropout=dropout,
                                  moving_objects=moving_objects, seed=seed)
    written = pipeline.simulate_log(out, settings, log_format=log_format, message=message, force=force)
    for path in written:
        click.echo(str(path))


@main.command()
@input_files
@click.option("--json", "as_json", is_flag=True, help="Machine-readable report on stdout.")
@click.option("--config", type=click.Path(path_type=Path), help="YAML settings file.")
@tile_options  # hook: tiles (issue 11)
@ros_options
@handle_errors
def inspect(logs: tuple[Path, ...], as_json: bool, config: Path | None, **ros: Any) -> None:
    """What is in LOGS for mapping: topics, scan geometry, frames, the poses build would use, warnings."""
    from abhm_cli import pipeline

    settings = _settings(config, {**_ros_flags(ros), **_tile_flags(ros)})  # hook: tiles (issue 11)
    report = pipeline.inspect(list(logs), settings)
    text = None if as_json else pipeline.format_inspection(report)
    if settings.tiles.enabled:  # hook: tiles (issue 11)
        report, text = _inspect_tiles(list(logs), settings, report, text)
    click.echo(json.dumps(report, indent=2, default=str) if as_json else text)


def run() -> None:
    """The console entry point (``abhm``, ``python -m abhm_cli``): the SIGINT policy holds for the
    whole process, so a Ctrl-C at any moment after start-up ends it with exit 130 or lets it
    finish, never by the signal. The command's exit code is final: the process then leaves with
    ``os._exit``, so no late Ctrl-C during interpreter shutdown (which hands SIGINT back to the
    default action) can turn it into death by the signal. Every output is committed by then."""
    interrupts.install_for_process()
    code: int = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            click.echo(exc.code, err=True)
    except KeyboardInterrupt:
        interrupts.ignore_from_now()
        click.echo("Error: interrupted", err=True)
        code = EXIT_INTERRUPTED
    finally:
        interrupts.ignore_from_now()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(code)
