"""The ``abhm`` command line: parse options, call the pipeline, map errors to exit codes.

Exit codes: 0 ok, 1 other failure, 2 usage error, 3 bad input; interrupted (checkpoint written):
130 by Ctrl-C, 143 by SIGTERM, 129 by SIGHUP (128 + the signal, abhm_cli.interrupts).

Over 400 lines: one click command per abhm command (build, samples, predict, evaluate, simulate,
inspect, config), each declaring its options, calling one library function and printing what it
returns, beside the one error translator (``handle_errors``); the options several commands share are
declared in cli_options.py.
"""

from __future__ import annotations

import errno
import functools
import json
import math
import os
import resource
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from abhm_cli import interrupts
from abhm_cli.config import PLACEMENTS
from abhm_cli.cli_tiles import _build_tiled, _inspect_tiles, _tile_flags, tile_options  # hook: tiles (issue 11)
from abhm_cli.cli_options import (CONFIG_HELP, FLAG_NAMES, FORCE_HELP, JSON_HELP, input_files, is_stdio, map_flags,
                                  map_options, parse_bounds, parse_floats, ros_flags, ros_options, sample_flags,
                                  setting_option, settings_from)
from abhm_cli.errors import (EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE, AbhmError, InputError, TrainingInterrupted,
                             UsageError)


def _say(message: str) -> None:
    """A message on stderr; a terminal that is gone (SIGHUP: writes fail with EIO) changes nothing."""
    try:
        click.echo(message, err=True)
    except (OSError, ValueError):
        pass


def _fail(message: str, code: int) -> None:
    _say(f"Error: {message}")
    sys.exit(code)


def _interrupted() -> None:
    interrupts.exiting()  # a second signal while we leave changes nothing
    _fail("interrupted", interrupts.exit_code())


def _exit_code(exc: AbhmError) -> int:
    """An interrupted command exits with the code of the signal that stopped it (130, 143, 129)."""
    return interrupts.exit_code() if exc.exit_code == EXIT_INTERRUPTED else exc.exit_code


def handle_errors(command: Callable[..., Any] | None = None, *,
                  loads_torch: bool = True) -> Any:
    """One place that turns exceptions into a one-line message and a documented exit code.
    ``loads_torch``: the command loads torch, so an address-space limit it cannot load under is
    refused first (``_require_address_space``)."""
    if command is None:
        return functools.partial(handle_errors, loads_torch=loads_torch)

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            if loads_torch:
                _require_address_space()
            return command(*args, **kwargs)
        except TrainingInterrupted as exc:
            interrupts.exiting()
            _say(exc.line())
            sys.exit(_exit_code(exc))
        except AbhmError as exc:
            _fail(exc.line(), _exit_code(exc))
        except KeyboardInterrupt:
            _interrupted()
        except click.ClickException as exc:  # e.g. click.BadParameter raised inside a command: usage
            _fail(exc.format_message(), exc.exit_code if exc.exit_code != 1 else EXIT_USAGE)
        except Exception as exc:  # the last line of defence against tracebacks (re-raised with ABHM_DEBUG)
            message = _failure(exc)
            if message is None:
                if os.environ.get("ABHM_DEBUG"):
                    raise
                message = f"internal error: {exc.__class__.__name__}: {exc} (set ABHM_DEBUG=1 for a traceback)"
            _fail(message, EXIT_FAILURE)

    return wrapper


def _failure(exc: Exception) -> str | None:
    """The message of an exception that is not abhm's own but has a known cause (exit code 1)."""
    unloadable = _load_failure(exc)
    if unloadable is not None:
        return unloadable
    # torch's allocator reports a failed allocation as a RuntimeError.
    if isinstance(exc, MemoryError) or (isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc)):
        return ("out of memory (set ABHM_MEMORY_LIMIT to what this machine can spare, or reduce the problem: "
                f"coarser resolution, smaller bounds){_limit_note()}")
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            what = "the disk is full (no space left on device)"
        elif isinstance(exc, PermissionError):
            what = "permission denied"
        else:
            what = exc.strerror or str(exc)
        return f"{where}{what}"
    return None


# -- torch under a limit on the address space (ulimit -v, RLIMIT_AS) ----------------------------------
# Loading torch maps about 600 MB of libraries (measured: torch, numpy and Pillow load under a limit of
# 645 MB, not under 635 MB; a small build needs about 800 MB). Below that the loader fails in ways
# Python cannot always catch (glibc or OpenBLAS abort the process when thread-local data cannot be
# mapped), so a command that loads torch first checks the limit, and a library that still cannot be
# mapped above it gives the same one line (exit 1).
MIN_ADDRESS_SPACE = 640 << 20
_NO_MEMORY = ("failed to map segment", "cannot allocate memory", "cannot map zero-fill pages")


def _address_space_limit() -> int | None:
    """The soft ``RLIMIT_AS`` in bytes, None when unlimited."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    return None if soft == resource.RLIM_INFINITY else soft


def _megabytes(count: int) -> str:
    return f"{count / (1 << 20):.0f} MB"


def _limit_note() -> str:
    limit = _address_space_limit()
    return "" if limit is None else f"; the address-space limit (ulimit -v) is {_megabytes(limit)}"


def _too_low(limit: int | None) -> str:
    if limit is None:
        return "not enough memory to map it"
    return (f"the address-space limit (ulimit -v) of {_megabytes(limit)} is too low: torch needs at least "
            f"{_megabytes(MIN_ADDRESS_SPACE)}, a small map about 1 GB; raise it (ulimit -v unlimited)")


def _require_address_space() -> None:
    limit = _address_space_limit()
    if limit is not None and limit < MIN_ADDRESS_SPACE:
        _fail(f"cannot load torch: {_too_low(limit)}", EXIT_FAILURE)


def _during_import(exc: BaseException) -> bool:
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        tb = tb.tb_next
    return False


def _load_failure(exc: BaseException) -> str | None:
    """The message of a library that could not be loaded for lack of memory (an ImportError or a
    loader's OSError saying so, a MemoryError while importing), else None."""
    text = str(exc)
    if isinstance(exc, MemoryError):
        lacking = _during_import(exc)
    else:
        lacking = any(what in text.lower() for what in _NO_MEMORY) and (
            isinstance(exc, ImportError) or (isinstance(exc, OSError) and _during_import(exc)))
    if not lacking:
        return None
    return f"cannot load a native library{f' ({text})' if text else ''}: {_too_low(_address_space_limit())}"


class AbhmGroup(click.Group):
    """The command group: the signal policy of abhm_cli.interrupts for the whole run, and a signal
    outside a command's own handling (while click parses) still exits 130 / 143 / 129, never by it."""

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
    _say(message)


def _warn(message: str) -> None:
    _info(f"Warning: {message}")


def _report_input(stats: Any) -> None:
    if stats.reader:
        _info(f"read: {stats.reader}")
    for warning in stats.warnings:
        _warn(warning)
    _info(f"input: {stats.summary()}")


def _json_out(data: Any) -> None:
    """A machine-readable summary on stdout (every message goes to stderr)."""
    from abhm_cli.reports import json_default

    click.echo(json.dumps(data, indent=2, default=json_default))


def _print_version(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    if not value or ctx.resilient_parsing:
        return
    from abhm_cli.versions import versions

    click.echo(versions())
    ctx.exit()


@click.group(cls=AbhmGroup, context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
              help="Print the versions of abhm, Python, torch, rosbags, numpy and the other libraries, and exit.")
def main() -> None:
    """Continuous occupancy maps from lidar logs with Automorphing Bayesian Hilbert Maps.

    Shell completion (bash, zsh, fish): eval "$(_ABHM_COMPLETE=bash_source abhm)" (see the README).
    """
    from abhm_cli.config import unknown_environment

    for warning in unknown_environment():
        _warn(warning)


def _progress(label: str, total: int = 0) -> Any:
    from abhm_cli.progress import Progress

    return Progress(total, label)


@main.command()
@input_files
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output directory.")
@click.option("--config", type=click.Path(path_type=Path), help=CONFIG_HELP)
@setting_option("--hinge-spacing", setting="model.hinge_spacing", type=float, metavar="M",
                help="Metres between hinges at initialisation.")
@setting_option("--iterations", setting="train.iterations", type=int, metavar="N", help="SVI steps.")
@setting_option("--seed", setting="train.seed", type=int, help="Seed for samples, split, hinges and training.")
@setting_option("--max-range", setting="samples.max_range", type=float, metavar="M",
                help="Beams at or beyond this (m) have no endpoint, only free space.")
@setting_option("--holdout", setting="holdout.spec", metavar="SPEC",
                help="none, or blocks:PCT:LEN (e.g. blocks:0.1:40, the Intel protocol).")
@setting_option("--placement", setting="model.placement", type=click.Choice(list(PLACEMENTS)),
                help="Hinge placement.")
@click.option("--freeze-positions", is_flag=True, default=None, show_default=False,
              help="Keep hinges where they were placed (setting model.learn_positions: false).")
@click.option("--freeze-lengthscales", is_flag=True, default=None, show_default=False,
              help="Keep lengthscales at the prior mode (setting model.learn_lengthscales: false).")
@setting_option("--aggregate", setting="model.aggregation_lengthscales", metavar="L1,L2,...",
                help="Kernel aggregation: fixed lengthscales per hinge, e.g. 5,1,0.1.")
@setting_option("--batch-size", setting="train.batch_size", type=int, metavar="N", help="Points per SVI step.")
@setting_option("--threads", setting="train.threads", type=int, metavar="N",
                help="Torch CPU threads (0: torch's default).")
@click.option("--resume", is_flag=True, help="Continue from DIR/checkpoint.npz with the stored settings.")
@click.option("--force", is_flag=True, help=FORCE_HELP)
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
@tile_options  # hook: tiles (issue 11)
@ros_options
@handle_errors
def build(logs: tuple[Path, ...], out_dir: Path, config: Path | None, hinge_spacing: float | None,
          iterations: int | None, seed: int | None, max_range: float | None, holdout: str | None,
          placement: str | None, freeze_positions: bool | None, freeze_lengthscales: bool | None,
          aggregate: str | None, batch_size: int | None, threads: int | None, resume: bool, force: bool,
          as_json: bool, **ros: Any) -> None:
    """Train an ABHM map from LOGS into OUT (model.npz, config.yaml, elbo.csv, checkpoint.npz)."""
    from abhm_cli import pipeline

    flags = {
        **sample_flags(max_range, seed),
        "model.hinge_spacing": hinge_spacing,
        "train.iterations": iterations,
        "holdout.spec": holdout,
        "model.placement": placement,
        "model.learn_positions": False if freeze_positions else None,
        "model.learn_lengthscales": False if freeze_lengthscales else None,
        "model.aggregation_lengthscales": parse_floats(aggregate, "--aggregate"),
        "train.batch_size": batch_size,
        "train.threads": threads,
        **ros_flags(ros),
        **_tile_flags(ros),  # hook: tiles (issue 11)
    }
    base = pipeline.stored_settings(out_dir) if resume else None
    settings = settings_from(config, flags, base)
    if settings.tiles.enabled:  # hook: tiles (issue 11)
        return _build_tiled(list(logs), out_dir, settings, force=force, resume=resume, as_json=as_json)
    result = pipeline.build(list(logs), out_dir, settings, force=force, resume=resume,
                            progress=_progress("train", settings.train.iterations or 0))
    _report_input(result.sample_stats)
    _info(f"held out {result.held_out_scans} scans; trained on {result.train_samples} of {result.samples} samples "
          f"with {result.hinges} hinges, {result.train.steps} steps in {result.train.seconds:.1f} s"
          + (f" (resumed from step {result.train.resumed_from})" if result.train.resumed_from is not None else ""))
    _info(f"observed {result.observation['cells']:,} cells of {result.observation['resolution']:g} m "
          f"({result.observation['area_m2']:.1f} m^2) in frame {result.frame_id}")
    if as_json:
        _json_out(result.summary())
    else:
        click.echo(str(result.model_path))


@main.command()
@input_files
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Output CSV t,x,y,occupied ('-': stdout).")
@click.option("--config", type=click.Path(path_type=Path), help=CONFIG_HELP)
@setting_option("--max-range", setting="samples.max_range", type=float, metavar="M",
                help="Beams at or beyond this (m) have no endpoint, only free space.")
@setting_option("--seed", setting="train.seed", type=int, help="Seed of the free points drawn along the beams.")
@setting_option("--free-per-metre", setting="samples.free_per_metre", type=float, metavar="N",
                help="Free samples per metre of beam.")
@click.option("--force", is_flag=True, help=FORCE_HELP)
@ros_options
@handle_errors
def samples(logs: tuple[Path, ...], out: Path, config: Path | None, max_range: float | None, seed: int | None,
            free_per_metre: float | None, force: bool, **ros: Any) -> None:
    """Write the labelled free/occupied samples that build would train on."""
    from abhm_cli import pipeline

    settings = settings_from(config, {**sample_flags(max_range, seed), "samples.free_per_metre": free_per_metre,
                                  **ros_flags(ros)})
    target = sys.stdout if is_stdio(out) else out
    stats = pipeline.write_samples(list(logs), target, settings, force=force, progress=_progress("samples"))
    _report_input(stats)
    if not is_stdio(out):
        click.echo(str(out))


@main.command()
@click.argument("model_path", metavar="MODEL", type=click.Path(path_type=Path))
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Output prefix for rasters, or the output CSV with --points ('-': stdout).")
@click.option("--resolution", type=float, default=0.05, help="Metres per cell.")
@click.option("--bounds", help="XMIN,YMIN,XMAX,YMAX (default: the extent of the training data).")
@click.option("--points", "points_file", type=click.Path(path_type=Path),
              help="CSV x,y of query points ('-': stdin); writes x,y,occupancy,variance,known.")
@click.option("--nav2-mode", type=click.Choice(["trinary", "scale", "raw"]), default="trinary",
              help="The nav2 map image: trinary PGM (0 occupied, 254 free, 205 unknown), scale (RGBA PNG of the "
                   "probabilities, unknown transparent) or raw (PGM of 100 p, 255 unknown).")
@map_options
@click.option("--force", is_flag=True, help=FORCE_HELP)
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
@handle_errors
def predict(model_path: Path, out: Path, resolution: float, bounds: str | None, points_file: Path | None,
            nav2_mode: str, config: Path | None, occupied_thresh: float | None, free_thresh: float | None,
            force: bool, as_json: bool) -> None:
    """Occupancy and variance from MODEL: rasters at any resolution, or at the points of a CSV.

    Cells no training beam observed are published unknown, never free (see the README).
    """
    from abhm_cli import model_file
    from abhm_cli import predict as prediction
    from abhm_cli.atomic import claimed
    from abhm_cli.publish import MapRule

    # Options first, before any input is read.
    if not (math.isfinite(resolution) and resolution > 0):
        raise UsageError("--resolution", f"must be a finite number of metres > 0, not {resolution!r}")
    given_bounds = parse_bounds(bounds)
    flags = map_flags(occupied_thresh, free_thresh)
    settings_from(config, flags)
    if is_stdio(out) and points_file is None:
        raise UsageError("-o", "'-' (stdout) needs --points: a raster is several files; give a prefix")
    if as_json and is_stdio(out):
        raise UsageError("--json", "and -o - would both write to stdout; write the CSV to a file")
    # A CSV is claimed (checked, and locked against other writers) before the model is loaded; a
    # raster's files by predict_raster.
    with claimed([out] if points_file is not None and not is_stdio(out) else [], force, "predict"):
        if points_file is not None and not is_stdio(points_file) and not points_file.exists():
            raise InputError(points_file, "no such file")  # before the model is loaded
        loaded = model_file.open_model(model_path)
        settings = loaded.map_settings(config, flags, labels=FLAG_NAMES)
        rule = MapRule.from_settings(settings.map)
        for warning in model_file.map_warnings(loaded, rule):
            _warn(warning)
        if points_file is not None:
            answered = prediction.predict_query_points(loaded, sys.stdin if is_stdio(points_file) else points_file,
                                                       sys.stdout if is_stdio(out) else out, rule)
    if points_file is not None:
        _info(f"{answered.points} points, {answered.known} known, {answered.points - answered.known} unknown")
        if as_json:
            _json_out(answered.summary(str(out)))
        elif not is_stdio(out):
            click.echo(str(out))
        return
    grid = prediction.RasterGrid(given_bounds or loaded.meta.raster_bounds, resolution)
    ticker = _progress("predict").ticker("predict", "rows")
    try:
        outputs = prediction.predict_raster(loaded.model, out, grid, nav2_mode=nav2_mode, force=force,
                                            on_tile=lambda done, total: ticker.update(done, total), rule=rule,
                                            observation=loaded.coverage, frame_id=loaded.frame_id)
    finally:
        ticker.close()
    counts = outputs.counts
    _info(f"raster {outputs.shape[1]} x {outputs.shape[0]} cells at {resolution:g} m: {counts['free']:,} free, "
          f"{counts['occupied']:,} occupied, {counts['unknown']:,} unknown")
    if as_json:
        _json_out({"model": str(model_path), **outputs.summary, "files": [str(p) for p in outputs.files]})
    else:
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
@click.option("--seed", type=int, default=0,
              help="Seed of the test-point sampling and of the HM / BHM training points.")
@click.option("--ogm-resolution", type=float, default=0.1, help="Cell size (m) of the occupancy-grid baseline.")
@click.option("--baseline-lengthscale", type=float, default=None, show_default=False,
              help="Fixed kernel lengthscale (m) of hm and bhm. Default: chosen among 0.5, 0.7 and 1 hinge "
                   "spacings by MNLL on held-out blocks of the training scans.")
@click.option("--map-resolution", type=float, default=0.05,
              help="Cell size (m) of the map metrics: wall precision / recall against a counting grid of the "
                   "training scans, IoU and passable doors against a ground truth.")
@click.option("--no-map-metrics", is_flag=True, help="Skip the map metrics (AUC / MNLL only).")
@map_options
@click.option("--force", is_flag=True, help=FORCE_HELP)
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP + " The whole report, as report.json.")
@ros_options
@handle_errors
def evaluate(model_path: Path, logs: tuple[Path, ...], out_dir: Path, ground_truth: Path | None, baselines: str,
             seed: int, ogm_resolution: float, baseline_lengthscale: float | None, map_resolution: float,
             no_map_metrics: bool, config: Path | None, occupied_thresh: float | None, free_thresh: float | None,
             force: bool, as_json: bool, **ros: Any) -> None:
    """AUC / MNLL / calibration of MODEL on held-out scans, a test log, or a ground truth."""
    from abhm_cli import evaluate as evaluation
    from abhm_cli import model_file, reports
    from abhm_cli.publish import MapRule

    options = evaluation.EvaluateOptions(seed=seed, baselines=[b.strip() for b in baselines.split(",") if b.strip()],
                                         ogm_resolution=ogm_resolution, baseline_lengthscale=baseline_lengthscale,
                                         map_resolution=None if no_map_metrics else map_resolution,
                                         ros_overrides=ros_flags(ros))
    options.validate()  # before any input is read
    flags = map_flags(occupied_thresh, free_thresh)
    settings_from(config, flags)
    loaded = model_file.open_model(model_path)
    options.map_rule = MapRule.from_settings(loaded.map_settings(config, flags, labels=FLAG_NAMES).map)
    if options.map_resolution is not None:
        for warning in model_file.map_warnings(loaded, options.map_rule):
            _warn(warning)
    report = evaluation.evaluate(loaded, list(logs), out_dir, ground_truth=ground_truth, options=options, force=force,
                                 progress=_progress("evaluate"))
    for line in reports.summary_lines(report.data):
        _info(line)
    if as_json:
        _json_out({**report.data, "files": [str(p) for p in report.files]})
    else:
        for path in report.files:
            click.echo(str(path))


@main.command()
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="Log to write: .log (CARMEN), .csv (CSV scans), .bag (ROS1), .mcap (bare ROS2 MCAP) or a "
                   "name without suffix (rosbag2 directory, MCAP storage); the ground truth goes beside it.")
@click.option("--format", "log_format", type=click.Choice(["carmen", "csv", "ros1", "ros2-sqlite3", "ros2-mcap",
                                                           "mcap", "mcap-ros1"]), show_default=False,
              help="Log format. Default: from the suffix.")
@click.option("--message", type=click.Choice(["laserscan", "pointcloud2"]), default="laserscan",
              help="ROS formats: the scan message type.")
@click.option("--world", type=click.Choice(["rooms", "corridors", "clutter", "warehouse"]), default="rooms",
              help="Kind of world: rooms joined by doors, corridors, a hall of clutter, or a warehouse of racks "
                   "(large maps, tiled builds).")
@click.option("--width", type=float, default=30.0, help="World width (m).")
@click.option("--height", type=float, default=20.0, help="World height (m).")
@click.option("--scans", type=int, default=300, help="Scans along the robot's path.")
@click.option("--beams", type=int, default=181, help="Beams per scan, over 180 degrees.")
@click.option("--max-range", type=float, default=12.0, help="Lidar range (m); beams reaching it are no-returns.")
@click.option("--noise", type=float, default=0.01, help="Range noise std dev (m).")
@click.option("--dropout", type=float, default=0.01, help="Probability of a lost beam.")
@click.option("--moving-objects", type=int, default=0, help="Discs moving through the world (not in the truth).")
@click.option("--seed", type=int, default=0, help="Seed of the world, the path and the noise.")
@click.option("--force", is_flag=True, help=FORCE_HELP)
@handle_errors
def simulate(out: Path, log_format: str | None, message: str, world: str, width: float, height: float, scans: int,
             beams: int, max_range: float, noise: float, dropout: float, moving_objects: int, seed: int,
             force: bool) -> None:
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
@click.option("--strict", is_flag=True,
              help="Exit 3 (bad input) when build would fail on these logs, after the report.")
@click.option("--config", type=click.Path(path_type=Path), help=CONFIG_HELP)
@tile_options  # hook: tiles (issue 11)
@ros_options
@handle_errors(loads_torch=False)
def inspect(logs: tuple[Path, ...], as_json: bool, strict: bool, config: Path | None, **ros: Any) -> None:
    """What is in LOGS for mapping: topics, scan geometry, frames, the poses build would use, warnings."""
    from abhm_cli import inspection

    settings = settings_from(config, {**ros_flags(ros), **_tile_flags(ros)})  # hook: tiles (issue 11)
    report = inspection.inspect(list(logs), settings)
    text = None if as_json else inspection.format_inspection(report)
    if settings.tiles.enabled:  # hook: tiles (issue 11)
        report, text = _inspect_tiles(list(logs), settings, report, text)
    click.echo(json.dumps(report, indent=2, default=str) if as_json else text)
    if strict and not report["build_ok"]:
        raise InputError(", ".join(str(p) for p in logs), f"build would fail: {report['build_problem']}")


@main.command("config")
@click.option("--defaults", is_flag=True, help="Every setting with its built-in default (no --config, no ABHM_*).")
@click.option("--config", type=click.Path(path_type=Path),
              help="YAML settings file to resolve over the defaults (and under the ABHM_* environment).")
@handle_errors(loads_torch=False)
def config_command(defaults: bool, config: Path | None) -> None:
    """Print every setting with its meaning and range, as a YAML file --config accepts: the defaults,
    or the effective settings (defaults < --config FILE < ABHM_* environment)."""
    from abhm_cli.config import describe_settings

    click.echo(describe_settings() if defaults else describe_settings(settings_from(config, {})), nl=False)


def run() -> None:
    """The command line, as the entry point (``abhm``, ``python -m abhm_cli``: abhm_cli.__main__)
    runs it once the signal policy is installed: it holds for the whole process, so a Ctrl-C,
    SIGTERM or SIGHUP at any moment after start-up ends it with exit 130, 143 or 129 or lets it
    finish, never by the signal. The command's exit code is final: the
    process then leaves with ``os._exit``, so no late signal during interpreter shutdown (which
    hands the signals back to their default action) can turn it into death by the signal. Every
    output is committed by then."""
    interrupts.install_for_process()
    code: int = 0
    try:
        main(prog_name="abhm")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            click.echo(exc.code, err=True)
    except KeyboardInterrupt:
        interrupts.ignore_from_now()
        _say("Error: interrupted")
        code = interrupts.exit_code()
    finally:
        interrupts.ignore_from_now()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(code)
