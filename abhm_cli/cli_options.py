"""The options the commands share, declared once: flags derived from the settings (their help names
the setting and its built-in default), the reading options of every command that reads logs, the map
options, how they become dotted settings, and the parsing of option values.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from abhm_cli.cli_tiles import TILE_FLAG_NAMES  # hook: tiles (issue 11)
from abhm_cli.config import InputSettings, RosSettings, Settings, default_of
from abhm_cli.errors import UsageError

STDIO = "-"


def is_stdio(path: Path | None) -> bool:
    return path is not None and str(path) == STDIO


def parse_floats(text: str | None, option: str) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise UsageError(option, f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise UsageError(option, f"expected finite numbers, got {text!r}")
    return values


def parse_bounds(text: str | None) -> tuple[float, float, float, float] | None:
    values = parse_floats(text, "--bounds")
    if values is None:
        return None
    if len(values) != 4 or values[0] >= values[2] or values[1] >= values[3]:
        raise UsageError("--bounds", f"expected XMIN,YMIN,XMAX,YMAX with XMIN < XMAX and YMIN < YMAX, got {text!r}")
    return values[0], values[1], values[2], values[3]


def shown_default(value: Any) -> str:
    """A setting's default as help shows it."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return ",".join(str(v) for v in value) or "none"
    return str(value)


def setting_option(*decls: str, setting: str, help: str, **kwargs: Any) -> Callable[..., Any]:
    """An option that sets one dotted setting: its help names the setting and shows its built-in
    default (the effective value may come from --config or ABHM_* instead)."""
    return click.option(*decls, help=f"{help}  [setting: {setting}; default: {shown_default(default_of(setting))}]",
                        show_default=False, **kwargs)


CONFIG_HELP = "YAML settings file; `abhm config --defaults` prints every setting with its default and meaning."
FORCE_HELP = "Overwrite the outputs of an earlier run (only abhm's own files)."
JSON_HELP = "Print a machine-readable JSON summary on stdout (messages stay on stderr)."

input_files = click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))

def _reader_option(section_name: str, section: type,
                   setting: dataclasses.Field[Any]) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """The flag of one reading setting: its name with dashes, its type, choices and help text, which
    names the setting and shows its built-in default."""
    kind = typing.get_type_hints(section)[setting.name]
    dotted = f"{section_name}.{setting.name}"
    name = "--" + setting.name.replace("_", "-")
    text = f"{setting.metadata['help']}  [setting: {dotted}; default: {shown_default(default_of(dotted))}]"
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
        command = _reader_option(name, sections[name], setting)(command)
    return command


def ros_flags(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Pop the reading options out of a command's keyword arguments as dotted settings."""
    return {f"{name}.{setting.name}": kwargs.pop(setting.name) for name, setting in READER_SETTINGS}


MAP_OPTIONS = [
    click.option("--config", type=click.Path(path_type=Path),
                 help="YAML settings file, over the settings stored in the model (its map section applies here; "
                      "`abhm config --defaults` lists every setting)."),
    setting_option("--occupied-thresh", setting="map.occupied_thresh", type=float, metavar="P",
                   help="Cells with p >= P read occupied."),
    setting_option("--free-thresh", setting="map.free_thresh", type=float, metavar="P",
                   help="Known cells with p <= P read free (a trinary YAML always says nav2's 0.65 / 0.196)."),
]


def map_options(command: Callable[..., Any]) -> Callable[..., Any]:
    for option in reversed(MAP_OPTIONS):
        command = option(command)
    return command


def map_flags(occupied_thresh: float | None, free_thresh: float | None) -> dict[str, Any]:
    return {"map.occupied_thresh": occupied_thresh, "map.free_thresh": free_thresh}


# The command-line flag of each dotted setting, to name it in messages as the user wrote it.
FLAG_NAMES = {
    "samples.max_range": "--max-range", "train.seed": "--seed", "model.hinge_spacing": "--hinge-spacing",
    "train.iterations": "--iterations", "holdout.spec": "--holdout", "model.placement": "--placement",
    "model.aggregation_lengthscales": "--aggregate", "train.batch_size": "--batch-size", "train.threads": "--threads",
    "samples.free_per_metre": "--free-per-metre",
    **{f"{name}.{f.name}": "--" + f.name.replace("_", "-") for name, f in READER_SETTINGS},
    "map.occupied_thresh": "--occupied-thresh", "map.free_thresh": "--free-thresh",
    **TILE_FLAG_NAMES,  # hook: tiles (issue 11)
}


def settings_from(config: Path | None, flags: dict[str, Any], base: dict[str, Any] | None = None) -> Settings:
    """The settings of a command: defaults < ``base`` < ``config`` < ABHM_* < ``flags``, named as typed."""
    from abhm_cli.config import resolve_settings

    return resolve_settings(config, flags, base=base, labels=FLAG_NAMES)


def sample_flags(max_range: float | None, seed: int | None) -> dict[str, Any]:
    return {"samples.max_range": max_range, "train.seed": seed}
