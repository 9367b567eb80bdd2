"""Typed settings: built-in defaults < --config YAML < ABHM_* environment < command-line flags.

Every field has a default here; ``Settings.to_dict`` is what is written to ``DIR/config.yaml``.
Environment variables are named ``ABHM_<SECTION>_<FIELD>`` in upper case, e.g.
``ABHM_TRAIN_ITERATIONS=2000`` or ``ABHM_MODEL_HINGE_SPACING=0.5``.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from abhm_cli.config_tiles import KeyframeSettings, TileSettings  # hook: tiles (issue 11)
from abhm_cli.config_tiles import validate as validate_tiles  # hook: tiles (issue 11)
from abhm_cli.errors import InputError, UsageError

PLACEMENTS = ("grid", "mc", "halton", "ghalton", "sobol")


@dataclass
class InputSettings:
    # FLASER lines carry no beam angles: beam i of n at theta - fov/2 + i * fov/n ("ramos-ott",
    # the Intel benchmark convention), or spread over [-fov/2, +fov/2] inclusive ("inclusive").
    # "auto" uses ramos-ott for even counts (180, 360) and inclusive for odd ones (181, 361).
    flaser_angles: str = "auto"
    flaser_fov_deg: float = 180.0


@dataclass
class RosSettings:
    """How ROS logs become scans (formats/ros.md)."""

    scan_topic: str | None = None      # required when a log holds several scan topics
    pose_source: str = "auto"          # auto | tf | odom | pose
    pose_topic: str | None = None      # odometry / pose topic when several exist
    fixed_frame: str | None = None     # default: the root of the tf tree the scan frame hangs from
    typestore: str = "ros2_humble"     # message definitions for bags that store none (Humble-era sqlite3)
    deskew: bool = False               # per-beam poses from time_increment
    cloud_z_min: float = -0.1          # PointCloud2: the height band kept as the 2D slice (m)
    cloud_z_max: float = 0.1
    cloud_frame: str | None = None     # frame the band is applied in (default: the cloud's own)


@dataclass
class SampleSettings:
    max_range: float = 40.0          # beams at or beyond this are no-return: free points only
    free_per_metre: float = 0.5      # free samples per metre of beam, drawn uniformly at random
    hit_margin: float = 0.1          # free samples stop this far before the hit
    no_return_free_cap: float = 10.0  # a no-return beam gives free points up to this distance
    min_free_per_beam: int = 1


@dataclass
class PriorSettings:
    # None means "derived from the hinge spacing s" (see model/priors.py and the README):
    weight_mean: float = 0.0
    weight_var: float = 100.0
    lengthscale: float | None = None   # prior mode of the lengthscale; default: 0.7 s
    gamma_shape: float = 2.0           # alpha of Gamma(alpha, beta) on gamma = 1/(2 l^2)
    position_var: float | None = None  # variance of the hinge position prior; default: s^2


@dataclass
class ModelSettings:
    hinge_spacing: float = 0.35
    placement: str = "grid"
    learn_positions: bool = True
    learn_lengthscales: bool = True
    # Kernel aggregation (paper section 3.1): fixed lengthscales hinged on every hinge. Empty: one
    # learned SE kernel per hinge (ABHM).
    aggregation_lengthscales: list[float] = field(default_factory=list)
    cutoff: float = 3.0               # kernels are truncated beyond cutoff * max(prior lengthscale, aggregation ones) per axis
    bounds_margin: float = 1.0        # metres added around the samples' extent when placing hinges
    priors: PriorSettings = field(default_factory=PriorSettings)


@dataclass
class TrainSettings:
    iterations: int = 3000
    batch_size: int = 4096
    learning_rate: float = 0.05
    checkpoint_every: int = 500
    warmup_fraction: float = 0.2       # first steps fit weights only (kernels fixed), then everything
    neighbour_refresh: int = 50        # steps between rebuilds of the hinge spatial hash
    seed: int = 0
    threads: int = 0                   # torch threads; 0 leaves torch's default


@dataclass
class HoldoutSettings:
    # "none" or "blocks:PCT:LEN" (hold out PCT of scans as random blocks of LEN consecutive scans)
    spec: str = "none"


@dataclass
class Settings:
    input: InputSettings = field(default_factory=InputSettings)
    ros: RosSettings = field(default_factory=RosSettings)
    samples: SampleSettings = field(default_factory=SampleSettings)
    model: ModelSettings = field(default_factory=ModelSettings)
    train: TrainSettings = field(default_factory=TrainSettings)
    holdout: HoldoutSettings = field(default_factory=HoldoutSettings)
    tiles: TileSettings = field(default_factory=TileSettings)              # hook: tiles (issue 11)
    keyframes: KeyframeSettings = field(default_factory=KeyframeSettings)  # hook: tiles (issue 11)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "settings") -> "Settings":
        settings = cls()
        _merge(settings, data, source, prefix="")
        settings.validate(source)
        return settings

    def validate(self, source: str = "settings") -> None:
        def bad(message: str) -> None:
            raise UsageError(source, message)

        if self.model.placement not in PLACEMENTS:
            bad(f"model.placement must be one of {', '.join(PLACEMENTS)}, not {self.model.placement!r}")
        if self.model.hinge_spacing <= 0:
            bad("model.hinge_spacing must be positive")
        if self.model.cutoff <= 0:
            bad("model.cutoff must be positive")
        if any(l <= 0 for l in self.model.aggregation_lengthscales):
            bad("model.aggregation_lengthscales must be positive")
        if self.samples.max_range <= 0 or self.samples.free_per_metre < 0 or self.samples.hit_margin < 0:
            bad("samples.max_range must be positive, free_per_metre and hit_margin not negative")
        if self.train.iterations < 0 or self.train.batch_size <= 0 or self.train.learning_rate <= 0:
            bad("train.iterations must be >= 0, batch_size and learning_rate positive")
        if self.train.checkpoint_every <= 0:
            bad("train.checkpoint_every must be positive")
        if self.input.flaser_angles not in ("auto", "ramos-ott", "inclusive"):
            bad("input.flaser_angles must be auto, ramos-ott or inclusive")
        p = self.model.priors
        if p.weight_var <= 0 or p.gamma_shape <= 0:
            bad("model.priors.weight_var and gamma_shape must be positive")
        if (p.lengthscale is not None and p.lengthscale <= 0) or (p.position_var is not None and p.position_var <= 0):
            bad("model.priors.lengthscale and position_var must be positive")
        parse_holdout(self.holdout.spec, source)
        if self.ros.pose_source not in ("auto", "tf", "odom", "pose"):
            bad("ros.pose_source must be auto, tf, odom or pose")
        if self.ros.cloud_z_min > self.ros.cloud_z_max:
            bad("ros.cloud_z_min must not exceed ros.cloud_z_max")
        validate_tiles(self.tiles, self.keyframes, bad)  # hook: tiles (issue 11)


def parse_holdout(spec: str, source: str = "--holdout") -> tuple[float, int] | None:
    """``none`` -> None; ``blocks:PCT:LEN`` -> (fraction, block length). PCT is 0.1 or 10 (%)."""
    if spec in ("", "none"):
        return None
    parts = spec.split(":")
    try:
        if len(parts) != 3 or parts[0] != "blocks":
            raise ValueError
        pct, length = float(parts[1]), int(parts[2])
    except ValueError:
        raise UsageError(source, f"holdout must be 'none' or 'blocks:PCT:LEN', not {spec!r}") from None
    fraction = pct / 100.0 if pct > 1 else pct
    if not 0 < fraction < 1 or length < 1:
        raise UsageError(source, f"holdout {spec!r}: PCT must be in (0, 1) or (0, 100) and LEN >= 1")
    return fraction, length


def _field_type(obj: Any, name: str) -> Any:
    return typing.get_type_hints(type(obj))[name]


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where)
    if origin is list:
        if isinstance(value, str):
            value = [v for v in value.replace(",", " ").split() if v]
        if not isinstance(value, (list, tuple)):
            raise UsageError(where, f"expected a list, got {value!r}")
        return [_coerce(v, args[0], where) for v in value]
    try:
        if annotation is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
                return True
            if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
                return False
            if isinstance(value, int) and value in (0, 1):
                return bool(value)
            raise ValueError
        if annotation is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        if annotation is float:
            return float(value)
        if annotation is str:
            return str(value)
    except (TypeError, ValueError):
        raise UsageError(where, f"{value!r} is not a valid {getattr(annotation, '__name__', annotation)}") from None
    return value


def _merge(target: Any, data: Mapping[str, Any], source: str, prefix: str) -> None:
    if not isinstance(data, Mapping):
        raise UsageError(source, f"{prefix or 'top level'} must be a mapping")
    names = {f.name for f in dataclasses.fields(target)}
    for key, value in data.items():
        where = f"{prefix}{key}"
        if key not in names:
            raise UsageError(source, f"unknown setting {where!r}")
        current = getattr(target, key)
        if dataclasses.is_dataclass(current):
            _merge(current, value, source, prefix=f"{where}.")
        else:
            setattr(target, key, _coerce(value, _field_type(target, key), f"{source}: {where}"))


def load_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except FileNotFoundError:
        raise InputError(p, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(p, f"cannot read: {exc}") from None
    except yaml.YAMLError as exc:
        raise InputError(p, f"not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise InputError(p, "the top level must be a mapping of sections")
    return data


def environment_overrides(environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Collect ``ABHM_<SECTION>_<FIELD>`` variables into a nested dict (priors: ABHM_PRIORS_<FIELD>)."""
    environ = os.environ if environ is None else environ
    defaults = Settings()
    out: dict[str, Any] = {}
    sections = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(defaults)}
    for section, obj in sections.items():
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                for g in dataclasses.fields(value):
                    key = f"ABHM_{f.name}_{g.name}".upper()
                    if key in environ:
                        out.setdefault(section, {}).setdefault(f.name, {})[g.name] = environ[key]
                continue
            key = f"ABHM_{section}_{f.name}".upper()
            if key in environ:
                out.setdefault(section, {})[f.name] = environ[key]
    return out


def resolve_settings(
    config_file: str | Path | None = None,
    flags: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
    base: Mapping[str, Any] | None = None,
) -> Settings:
    """defaults < base (e.g. a resumed run's settings) < YAML < environment < flags (dotted keys)."""
    settings = Settings()
    if base:
        _merge(settings, base, "stored settings", prefix="")
    if config_file is not None:
        _merge(settings, load_yaml(config_file), str(config_file), prefix="")
    _merge(settings, environment_overrides(environ), "environment", prefix="")
    nested: dict[str, Any] = {}
    for dotted, value in (flags or {}).items():
        if value is None:
            continue
        node = nested
        *heads, last = dotted.split(".")
        for h in heads:
            node = node.setdefault(h, {})
        node[last] = value
    _merge(settings, nested, "command line", prefix="")
    settings.validate(str(config_file) if config_file else "settings")
    return settings


def dump_yaml(settings: Settings) -> str:
    return yaml.safe_dump(settings.to_dict(), sort_keys=False)
