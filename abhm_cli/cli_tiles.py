"""The options and output of tiled builds on ``abhm build`` / ``abhm inspect`` (issue 11).

cli.py takes them through a marked hook: ``@tile_options`` on the commands, ``_tile_flags`` into
the dotted settings, and ``_build_tiled`` / ``_inspect_tiles`` when ``tiles.size`` is set.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

TILE_OPTIONS = [
    click.option("--tile-size", help="Split the map into square tiles of this many metres (or 'auto': from a "
                                     "memory estimate), each an ABHM trained on its samples plus a margin."),
    click.option("--tile-margin", type=float,
                 help="Metres of data around each tile (default: twice the kernel radius)."),
    click.option("--scheduler", help="Tiles: a running Dask scheduler, tcp://HOST:PORT (default: an embedded "
                                     "LocalCluster)."),
    click.option("--workers", type=int, help="Tiles: LocalCluster worker processes (default: one per core)."),
    click.option("--min-travel", type=float, help="Keyframes: keep a scan when the laser moved this many metres "
                                                  "since the last kept scan (or turned --min-rotation)."),
    click.option("--min-rotation", type=float, help="Keyframes: ... or turned this many degrees."),
]
TILE_KEYS = {"tile_size": "tiles.size", "tile_margin": "tiles.margin", "scheduler": "tiles.scheduler",
             "workers": "tiles.workers", "min_travel": "keyframes.min_travel",
             "min_rotation": "keyframes.min_rotation_deg"}
# How each of these settings is named in messages when the user gave it as a flag (cli.FLAG_NAMES).
TILE_FLAG_NAMES = {dotted: "--" + name.replace("_", "-") for name, dotted in TILE_KEYS.items()}


def tile_options(command: Callable[..., Any]) -> Callable[..., Any]:
    for option in reversed(TILE_OPTIONS):
        command = option(command)
    return command


def _tile_flags(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Pop the tile and keyframe options out of a command's keyword arguments as dotted settings."""
    return {dotted: kwargs.pop(name, None) for name, dotted in TILE_KEYS.items()}


def _info(message: str) -> None:
    click.echo(message, err=True)


def _build_tiled(logs: list[Path], out_dir: Path, settings: Any, *, force: bool, resume: bool,
                 as_json: bool = False) -> None:
    import json

    from abhm_cli.tiled_build import build_tiled

    result = build_tiled(logs, out_dir, settings, force=force, resume=resume)
    stats = result.sample_stats
    if stats.reader:
        _info(f"read: {stats.reader}")
    for warning in [*stats.warnings, *result.warnings]:
        _info(f"Warning: {warning}")
    _info(f"input: {stats.summary()}")
    if result.auto:
        _info(f"tile size {result.auto}")
    spread = sorted(result.tile_seconds)
    timing = (f"; tile time min {spread[0]:.1f} s, median {spread[len(spread) // 2]:.1f} s, max {spread[-1]:.1f} s"
              if spread else "")
    where = f" on {result.workers} workers ({result.address})" if result.trained else ""
    _info(f"{result.tiles} tiles of {result.grid.size:g} m (margin {result.grid.margin:g} m): trained {result.trained}"
          f"{f', reused {result.reused} from the interrupted build' if result.reused else ''}{where} in "
          f"{result.train_seconds:.1f} s{timing}")
    _info(f"held out {result.held_out_scans} scans; trained on {result.train_samples} samples (tile margins "
          f"included) with {result.hinges} hinges; build {result.seconds:.1f} s")
    observation = result.observation
    _info(f"observed {observation['cells']:,} cells of {observation['resolution']:g} m "
          f"({observation['area_m2']:.1f} m^2) in frame {result.frame_id}")
    if as_json:
        click.echo(json.dumps(result.summary(), indent=2, default=str))
    else:
        click.echo(str(result.model_path))


def _inspect_tiles(logs: list[Path], settings: Any, report: dict[str, Any],
                   text: str | None) -> tuple[dict[str, Any], str | None]:
    from abhm_cli.tiled_build import format_plan, plan

    report["tiles"] = plan(logs, settings)
    return report, None if text is None else text + format_plan(report["tiles"])
