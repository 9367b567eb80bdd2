"""Typed settings: built-in defaults < --config YAML < ABHM_* environment < command-line flags.

Every field has a default here; ``Settings.to_dict`` is what is written to ``DIR/config.yaml``.
Environment variables are named ``ABHM_<SECTION>_<FIELD>`` in upper case, e.g.
``ABHM_TRAIN_ITERATIONS=2000`` or ``ABHM_MODEL_HINGE_SPACING=0.5``.

Over 400 lines: the one home of every setting. Its dataclass field (default), its range (``RULES``)
and its meaning (``HELP``) sit here side by side, with the one way a mapping becomes Settings (merge,
coercion, retired keys) and the order of the sources, so that adding a setting is an edit of this
file alone: cli_options.py derives the reading flags and ``abhm config --defaults`` the documentation.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import textwrap
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any, Mapping

import yaml

from abhm_cli.config_tiles import TILE_RULES, KeyframeSettings, TileSettings, check_tiles  # hook: tiles (issue 11)
from abhm_cli.errors import InputError, UsageError
from abhm_cli.input_files import load_yaml_text, read_small

PLACEMENTS = ("data", "grid", "mc", "halton", "ghalton", "sobol")


def _flag(default: Any, text: str, **more: Any) -> Any:
    """A field that is also a command-line flag of the commands that read logs (build, samples,
    evaluate, inspect): ``--`` + its name with dashes, ``text`` its help (cli.py derives them)."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": text, **more})
    return field(default=default, metadata={"help": text, **more})


@dataclass
class InputSettings:
    """How every log is read (the fields with help text are also flags)."""

    # FLASER lines carry no beam angles: beam i of n at theta - fov/2 + i * fov/n ("ramos-ott",
    # the Intel benchmark convention), or spread over [-fov/2, +fov/2] inclusive ("inclusive").
    # "auto" uses ramos-ott for even counts (180, 360) and inclusive for odd ones (181, 361).
    flaser_angles: str = "auto"
    flaser_fov_deg: float = 180.0
    start: str | None = _flag(None, "Skip scans before this time: an absolute stamp in seconds (the log's clock), "
                                    "or +S for S seconds after the first scan.", metavar="TIME")
    end: str | None = _flag(None, "Skip scans after this time: an absolute stamp in seconds, or +S after the "
                                  "first scan.", metavar="TIME")
    poses: str | None = _flag(None, "A TUM trajectory (timestamp tx ty tz qx qy qz qw, as evo writes it) that "
                                    "gives the scans their poses, in place of the log's tf / odometry.",
                                    metavar="FILE.tum")
    poses_frame: str | None = _flag(None, "ROS: the frame whose poses --poses holds (default: the scan frame); "
                                          "the log's static tf places the laser below it.", metavar="FRAME")
    # CARMEN and CSV logs name no frame: the frame their poses are in, recorded in the model and the
    # rasters (ROS logs record their fixed frame instead).
    frame_id: str = "map"

    def validate(self, source: str | None, label: Callable[[str], str]) -> None:
        from abhm_cli.time_window import check_window, parse_time

        try:
            start = parse_time(self.start, label("input.start"))
            end = parse_time(self.end, label("input.end"))
            check_window(start, end, (label("input.start"), label("input.end")))
        except UsageError as exc:
            raise UsageError(source, exc.message) from None
        if self.poses_frame is not None and self.poses is None:
            raise UsageError(source, f"{label('input.poses_frame')} names the frame of a --poses trajectory; "
                                     "give --poses too")
        if self.poses is not None and not self.poses.strip():
            raise UsageError(source, f"{label('input.poses')} must name a file")


POSE_SOURCES = ("auto", "tf", "odom", "pose")


@dataclass
class RosSettings:
    """How ROS logs become scans (formats/ros.md); the ROS options of build, samples, evaluate and
    inspect are these fields (cli.py derives them), validated here only."""

    scan_topic: list[str] = _flag([], "ROS: the LaserScan / PointCloud2 topic (required when there are several); "
                                      "repeat it, or give a comma list, to merge several (front and rear lidars).",
                                  metavar="TOPIC")
    pose_source: str = _flag("auto", "ROS: where poses come from.", choices=POSE_SOURCES)
    pose_topic: str | None = _flag(None, "ROS: the odometry or pose topic, when several exist.")
    fixed_frame: str | None = _flag(None, "ROS: the map frame (default: root of the tf tree above the scan frame; "
                                          "with --poses, the trajectory's frame, called map unless named here).")
    typestore: str = _flag("ros2_humble", "ROS: message definitions for bags that store none (default ros2_humble).")
    deskew: bool = _flag(False, "ROS: per-beam poses from time_increment.")
    cloud_z_min: float = _flag(-0.1, "PointCloud2: lowest height kept in the 2D slice (m).")
    cloud_z_max: float = _flag(0.1, "PointCloud2: highest height kept (m).")
    cloud_frame: str | None = _flag(None, "PointCloud2: frame the height band is applied in.")

    def __post_init__(self) -> None:
        if self.scan_topic is None:
            self.scan_topic = []
        elif isinstance(self.scan_topic, str):
            self.scan_topic = [t for t in self.scan_topic.replace(",", " ").split() if t]

    def validate(self, source: str | None = "settings") -> None:
        if self.pose_source not in POSE_SOURCES:
            raise UsageError(source, f"ros.pose_source must be {', '.join(POSE_SOURCES[:-1])} or {POSE_SOURCES[-1]}, "
                                     f"not {self.pose_source!r}")
        if self.cloud_z_min > self.cloud_z_max:
            raise UsageError(source, "ros.cloud_z_min must not exceed ros.cloud_z_max")
        from rosbags.typesys import Stores

        if self.typestore not in {s.value for s in Stores}:
            names = ", ".join(s.value for s in Stores if s.value != "empty")
            raise UsageError(source, f"ros.typestore: unknown typestore {self.typestore!r}; one of {names}")


@dataclass
class SampleSettings:
    max_range: float = 40.0          # beams at or beyond this are no-return: free points only
    free_per_metre: float = 0.5      # free samples per metre of beam, drawn uniformly at random
    hit_margin: float = 0.0          # free samples stop this far before the hit (README: why 0)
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
    hinge_spacing: float = 0.35       # open-space hinges: metres between them
    # data: hinges only where the samples are (open-space cells the beams reached, plus surface hinges
    # at the hits); grid, mc, halton, ghalton, sobol: fill the bounding box (the paper's experiments)
    placement: str = "data"
    surface_spacing: float = 0.1      # data placement: one surface hinge per cell of this size holding hits (0: none)
    surface_min_scans: int = 1        # ... of at least this many scans
    learn_positions: bool = True
    learn_lengthscales: bool = True
    # Kernel aggregation (paper section 3.1): fixed lengthscales hinged on every hinge. Empty: one
    # learned SE kernel per hinge (ABHM).
    aggregation_lengthscales: list[float] = field(default_factory=list)
    # kernels are truncated beyond cutoff * max(prior lengthscale, aggregation ones) per axis
    cutoff: float = 3.0
    bounds_margin: float = 1.0        # metres added around the samples' extent when placing hinges
    priors: PriorSettings = field(default_factory=PriorSettings)


@dataclass
class TrainSettings:
    # SVI steps; null: max(1000, 10 passes over the training samples), see train.auto_iterations
    iterations: int | None = None
    batch_size: int = 4096
    learning_rate: float = 0.05
    checkpoint_every: int = 500
    warmup_fraction: float = 0.5       # first steps fit weights only (kernels fixed), then everything (README: why 0.5)
    seed: int = 0
    threads: int = 0                   # torch threads; 0 leaves torch's default


@dataclass
class ObservationSettings:
    """The observation record a build stores in the model (abhm_cli/observation.py)."""

    resolution: float = 0.05           # cell side (m) of the record of what the beams observed


@dataclass
class MapSettings:
    """How predict and evaluate publish a map (formats/nav2-map.md): never free where nobody looked."""

    occupied_thresh: float = 0.95       # p >= this: occupied (why not 0.65: abhm_cli/publish.py)
    free_thresh: float = 0.25           # p <= this: free (if known)
    min_observed_fraction: float = 0.5  # a cell is known when this share of it was observed (0: test off)
    max_variance: float | None = 0.05   # ... and its predictive variance is at most this (None: test off)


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
    observation: ObservationSettings = field(default_factory=ObservationSettings)
    map: MapSettings = field(default_factory=MapSettings)
    tiles: TileSettings = field(default_factory=TileSettings)              # hook: tiles (issue 11)
    keyframes: KeyframeSettings = field(default_factory=KeyframeSettings)  # hook: tiles (issue 11)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "settings") -> "Settings":
        """Stored settings (a model file's): keys of retired settings are ignored."""
        settings = cls()
        _merge(settings, data, source, prefix="", stored=True)
        settings.validate(source)
        return settings

    def validate(self, source: str | None = "settings", labels: Mapping[str, str] | None = None) -> None:
        """Every setting in range (``RULES``) and every number finite; UsageError (exit 2) naming
        the first setting that is not (``labels``: how the user gave it, e.g. ``--max-range``).
        Runs before any input is read."""
        def label(dotted: str) -> str:
            return f"{labels[dotted]} ({dotted})" if labels and dotted in labels else dotted

        for dotted, rule in RULES.items():
            rule.check(label(dotted), _get(self, dotted), source)
        for dotted, value in _numbers(self):
            if isinstance(value, float) and not math.isfinite(value):
                raise UsageError(source, f"{label(dotted)} must be a finite number, not {value!r}")
        spacing = self.model.hinge_spacing
        lengthscale = self.model.priors.lengthscale if self.model.priors.lengthscale is not None \
            else LENGTHSCALE_PER_SPACING * spacing
        # the kernel radius, as model/build.py makes it: aggregated kernels are cut at their largest lengthscale
        aggregated = self.model.aggregation_lengthscales
        radius = self.model.cutoff * (max(aggregated) if aggregated else lengthscale)
        if radius < spacing / 2:
            raise UsageError(source, f"model.cutoff x lengthscale (the kernel radius, {radius:.3g} m) must reach half "
                                     f"the hinge spacing ({spacing / 2:g} m), or the map has holes between hinges: "
                                     "raise model.cutoff or " + ("model.aggregation_lengthscales" if aggregated
                                                                 else "model.priors.lengthscale"))
        parse_holdout(self.holdout.spec, source)
        self.ros.validate(source)
        self.input.validate(source, label)
        if self.input.poses is not None and (self.ros.pose_source != "auto" or self.ros.pose_topic):
            given = label("ros.pose_source" if self.ros.pose_source != "auto" else "ros.pose_topic")
            raise UsageError(source, f"{label('input.poses')} gives the poses: drop {given}, which chooses among the "
                                     "log's own")
        if self.map.free_thresh >= self.map.occupied_thresh:
            raise UsageError(source, f"{label('map.free_thresh')} ({self.map.free_thresh:g}) must be below "
                                     f"{label('map.occupied_thresh')} ({self.map.occupied_thresh:g})")
        frame = self.input.frame_id
        if not frame or frame != frame.strip() or any(c.isspace() for c in frame):
            raise UsageError(source, f"input.frame_id must be a frame name without spaces, not {frame!r}")
        check_tiles(self.tiles, radius, source, label)  # hook: tiles (issue 11)


# The prior lengthscale's default is this many hinge spacings (model/priors.py uses the same value).
LENGTHSCALE_PER_SPACING = 0.7
MAX_SEED = 2**63 - 1
# The ranges below are what training can use, each derived from a limit it meets (README, Reliability):
# Lengths (m): no sample lies more than 100 km from the origin (inputs.MAX_COORDINATE), so no length
# past that measures anything in a map; and float32 coordinates, the map's, keep 8 mm steps at 100 km
# (1 mm at 8 km): a kernel, a cell or a spacing below a millimetre cannot be placed.
MIN_LENGTH = 1e-3
MAX_LENGTH = 1e5
MAX_COUNT = 2**63 - 1           # counts are int64 in numpy / torch
MAX_ITERATIONS = 10**8          # the loss history keeps a row every 10 steps, at most 10^7 (model-npz.md)
MAX_KERNELS = 32                # kernels aggregated per hinge: each multiplies a step's work (the paper uses 3)
MAX_LEARNING_RATE = 1.0         # Adam moves a parameter by about this a step: a weight, a log gamma, a spacing
MIN_LEARNING_RATE = 1e-12       # a step this small moves no float32 parameter (and its decay stays > 0)
MAX_WEIGHT_MEAN = 1e3           # a logit past +-17 is already 0 or 1 in float32; training stops weights at 10^6
MIN_WEIGHT_VAR, MAX_WEIGHT_VAR = 1e-6, 1e12  # weight std from 1e-3 to 10^6, where training stops them
MIN_GAMMA_SHAPE, MAX_GAMMA_SHAPE = 1e-3, 1e6  # its Gamma rate stays a normal float32; 1e6 pins the lengthscale
MIN_RESOLUTION = MIN_LENGTH     # observation record: 2^30 cells of a millimetre reach past 100 km


@dataclass(frozen=True)
class Rule:
    """The range of one setting: ``low <= v`` (``low < v`` with ``open_low``), ``v <= high``, or one
    of ``choices``; None is allowed only where ``optional``, 0 besides the range where ``or_zero``;
    lists are checked element by element, and hold at most ``max_items``."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    choices: tuple[str, ...] = ()
    optional: bool = False
    text: str = ""   # how the range reads in a message, when not "> low and <= high"
    words: tuple[str, ...] = ()   # a text setting: these words, or a number in the range (tiles.size "auto")
    pattern: str = ""             # a text setting: must match this regular expression (tiles.scheduler)
    or_zero: bool = False         # 0 is allowed too (model.surface_spacing: 0 for none)
    max_items: int | None = None  # a list setting: at most this many items

    def check(self, dotted: str, value: Any, source: str | None) -> None:
        if value is None:
            if not self.optional:
                raise UsageError(source, f"{dotted} must be set")
            return
        if isinstance(value, list) and self.max_items is not None and len(value) > self.max_items:
            raise UsageError(source, f"{dotted} must be {self.describe()}, not {len(value)} values")
        for item in value if isinstance(value, list) else [value]:
            given = item
            if self.choices:
                if item not in self.choices:
                    raise UsageError(source, f"{dotted} must be one of {', '.join(self.choices)}, not {item!r}")
                continue
            if isinstance(item, str) and (self.words or self.pattern):
                if item in self.words or (self.pattern and re.fullmatch(self.pattern, item)):
                    continue
                try:
                    item = float(item)
                except ValueError:
                    item = None
                if item is None or self.pattern:
                    raise UsageError(source, f"{dotted} must be {self.describe()}, not {given!r}")
            if isinstance(item, float) and not math.isfinite(item):
                raise UsageError(source, f"{dotted} must be a finite number, not {item!r}")
            if self.or_zero and item == 0:
                continue
            too_low = self.low is not None and (item <= self.low if self.open_low else item < self.low)
            too_high = self.high is not None and (item >= self.high if self.open_high else item > self.high)
            if too_low or too_high:
                raise UsageError(source, f"{dotted} must be {self.describe()}, not {_brief(given)}")

    def describe(self) -> str:
        if self.text:
            return self.text
        low = "" if self.low is None else f"{'>' if self.open_low else '>='} {self.low:g}"
        high = "" if self.high is None else f"{'<' if self.open_high else '<='} {self.high:g}"
        numbers = " and ".join(p for p in (low, high) if p)
        if self.or_zero:
            numbers = f"0 or {numbers}"
        if self.max_items is not None:
            numbers = f"at most {self.max_items} values, each {numbers}"
        return " or ".join([f"a number {numbers}", *(repr(w) for w in self.words)]) if self.words else numbers


def _brief(value: Any) -> str:
    """A value as a message shows it: an integer of hundreds of digits is not written out."""
    text = repr(value)
    return text if len(text) <= 24 else f"{value:.4g}" if isinstance(value, (int, float)) else text[:21] + "..."


# The longest beam abhm follows (m): a beam's free space is swept cell by cell at the hinge spacing and
# the observation resolution, so a fan of beams costs time with the area it covers (40 scans of 31 beams
# 1 km long take minutes, 200 m seconds). 200 m is past every planar lidar and the slices of most 3D
# ones; bounds max_range and no_return_free_cap: every beam's free segment, the work one beam asks for.
MAX_BEAM_RANGE = 200.0
_BEAM = f"> 0 and <= {MAX_BEAM_RANGE:g} m, the longest beam abhm follows"
LENGTH = Rule(low=0, open_low=True, high=MAX_LENGTH)          # (0, 100 km]
DISTANCE = Rule(low=0, high=MAX_LENGTH)                       # [0, 100 km]
SPACING = Rule(low=MIN_LENGTH, high=MAX_LENGTH)               # [1 mm, 100 km]
COUNT = Rule(low=1, high=MAX_COUNT, text="an integer in [1, 2**63 - 1]")
RULES: dict[str, Rule] = {
    "input.flaser_angles": Rule(choices=("auto", "ramos-ott", "inclusive")),
    "input.flaser_fov_deg": Rule(low=0, open_low=True, high=360),
    "ros.cloud_z_min": Rule(low=-MAX_LENGTH, high=MAX_LENGTH),
    "ros.cloud_z_max": Rule(low=-MAX_LENGTH, high=MAX_LENGTH),
    "samples.max_range": Rule(low=0, open_low=True, high=MAX_BEAM_RANGE, text=_BEAM),
    "samples.free_per_metre": Rule(low=0, high=1000),  # a free point every millimetre at most
    "samples.hit_margin": DISTANCE,
    "samples.no_return_free_cap": Rule(low=0, high=MAX_BEAM_RANGE, text=f">= 0 and <= {MAX_BEAM_RANGE:g} m"),
    "samples.min_free_per_beam": Rule(low=0, high=1_000_000),
    "model.hinge_spacing": SPACING,
    "model.placement": Rule(choices=PLACEMENTS),
    "model.surface_spacing": Rule(low=MIN_LENGTH, high=MAX_LENGTH, or_zero=True),
    "model.surface_min_scans": COUNT,
    "model.aggregation_lengthscales": Rule(low=MIN_LENGTH, high=MAX_LENGTH, max_items=MAX_KERNELS),
    "model.cutoff": Rule(low=0, open_low=True, high=10),  # exp(-50): nothing is left beyond 10 lengthscales
    "model.bounds_margin": DISTANCE,
    "model.priors.weight_mean": Rule(low=-MAX_WEIGHT_MEAN, high=MAX_WEIGHT_MEAN),
    "model.priors.weight_var": Rule(low=MIN_WEIGHT_VAR, high=MAX_WEIGHT_VAR),
    "model.priors.lengthscale": Rule(low=MIN_LENGTH, high=MAX_LENGTH, optional=True),
    "model.priors.gamma_shape": Rule(low=MIN_GAMMA_SHAPE, high=MAX_GAMMA_SHAPE),
    # a position std from a millimetre to 100 km
    "model.priors.position_var": Rule(low=MIN_LENGTH**2, high=MAX_LENGTH**2, optional=True),
    "train.iterations": Rule(low=0, high=MAX_ITERATIONS, optional=True),
    "train.batch_size": COUNT,
    "train.learning_rate": Rule(low=MIN_LEARNING_RATE, high=MAX_LEARNING_RATE),
    "train.checkpoint_every": COUNT,
    "train.warmup_fraction": Rule(low=0, high=1),
    "train.seed": Rule(low=0, high=MAX_SEED, text="an integer in [0, 2**63 - 1]"),
    "train.threads": Rule(low=0, high=1024, text="an integer in [0, 1024] (0: torch's default)"),
    "observation.resolution": Rule(low=MIN_RESOLUTION, high=10),
    "map.occupied_thresh": Rule(low=0, high=1, open_low=True, open_high=True),
    "map.free_thresh": Rule(low=0, high=1, open_low=True, open_high=True),
    "map.min_observed_fraction": Rule(low=0, high=1),
    "map.max_variance": Rule(low=0, open_low=True, high=0.25, optional=True,
                             text="> 0 and <= 0.25 (the largest variance of a probability), or null"),
}
RULES.update({dotted: Rule(**spec) for dotted, spec in TILE_RULES.items()})  # hook: tiles (issue 11)


# What every setting means: `abhm config --defaults` prints them with the defaults (a test checks
# that every setting has one). Ranges come from RULES.
HELP: dict[str, str] = {
    "input.flaser_angles": "CARMEN FLASER beam angles (the lines carry none): ramos-ott puts beam i of n at "
                           "theta - fov/2 + i fov/n (the Intel convention), inclusive spreads them over "
                           "[-fov/2, +fov/2], auto takes ramos-ott for even beam counts and inclusive for odd",
    "input.flaser_fov_deg": "CARMEN FLASER field of view (degrees)",
    "input.frame_id": "the frame the poses of CARMEN and CSV logs are in (they name none; ROS logs record their "
                      "fixed frame); stored in the model and the rasters, a warning when it is not map",
    "samples.max_range": "beams at or beyond this (m) are no-returns: free points only, no endpoint",
    "samples.free_per_metre": "free training samples per metre of beam, drawn uniformly",
    "samples.hit_margin": "free samples stop this far (m) before the hit",
    "samples.no_return_free_cap": "a no-return beam gives free samples (and observes cells) up to this distance (m)",
    "samples.min_free_per_beam": "free samples per beam at least",
    "model.hinge_spacing": "metres between hinges at initialisation (lengths: at least a millimetre, which float32 "
                           "coordinates still resolve, and at most 100 km, the farthest a sample may lie from the "
                           "origin)",
    "model.placement": "initial hinge placement: data puts hinges only where the samples are (open-space cells "
                       "the beams reached, surface hinges at the hits); the others fill the bounding box",
    "model.surface_spacing": "data placement: one surface hinge per cell of this size (m) holding hits (0: none)",
    "model.surface_min_scans": "data placement: ... of at least this many scans",
    "model.learn_positions": "learn the hinge positions (false: the stationary variant)",
    "model.learn_lengthscales": "learn the lengthscales (false: fixed at the prior mode)",
    "model.aggregation_lengthscales": "kernel aggregation: fixed lengthscales (m) on every hinge; empty: one learned "
                                      "kernel per hinge (ABHM); each kernel multiplies the work of a step",
    "model.cutoff": "kernels are truncated beyond cutoff x the largest lengthscale on either axis",
    "model.bounds_margin": "metres added around the samples' extent when placing hinges",
    "model.priors.weight_mean": "prior mean of every weight (a logit beyond +-17 is already 0 or 1 in float32)",
    "model.priors.weight_var": "prior variance of every weight (a std of 1e-3 to 10^6, the weight at which training "
                                "stops as diverged)",
    "model.priors.lengthscale": "prior mode of the lengthscale (m; null: 0.7 x the hinge spacing)",
    "model.priors.gamma_shape": "shape alpha of the Gamma prior on gamma = 1/(2 l^2) (its rate stays a normal float32; "
                                 "10^6 pins the lengthscale to 0.1 %)",
    "model.priors.position_var": "variance of the hinge position prior (m^2; null: the hinge spacing squared)",
    "train.iterations": "SVI steps (null: at least 1000 and 10 passes over the training samples; at most 10^8, the "
                        "loss history a model file holds)",
    "train.batch_size": "training points per step",
    "train.learning_rate": "Adam's learning rate at the start (it decays to a tenth over the run); about what a step "
                           "moves a weight, a log lengthscale or a position (in hinge spacings) by",
    "train.checkpoint_every": "steps between checkpoints",
    "train.warmup_fraction": "share of the steps that fit the weights only, before positions and lengthscales learn",
    "train.seed": "seed of samples, split, hinge placement and training",
    "train.threads": "torch CPU threads (0: one, with a second core preparing the next batch; more than the CPUs "
                     "this process may use run as many as it may)",
    "holdout.spec": "none, or blocks:PCT:LEN: hold out PCT of the scans as random blocks of LEN consecutive scans",
    "tiles.size": "build: square tiles of this many metres, each its own ABHM on a Dask cluster, or auto (from a "
                  "memory estimate); null: one model over all the data",
    "tiles.margin": "build: metres of data around each tile (null: twice the kernel radius; at least the radius)",
    "tiles.scheduler": "build: tcp://HOST:PORT of a running Dask scheduler (null: an embedded LocalCluster)",
    "tiles.workers": "build: worker processes of the embedded cluster (0: one per core)",
    "tiles.connect_timeout": "build: seconds to reach the scheduler (and a worker) before giving up",
    "keyframes.min_travel": "keep a scan only when the laser moved this many metres since the last kept one "
                            "(or turned)",
    "keyframes.min_rotation_deg": "... or turned this many degrees (0 and 0: every scan is kept)",
    "observation.resolution": "build: cell side (m) of the record of the cells the training beams observed, "
                              "stored in the model and read at any output resolution (2^30 cells of at least a "
                              "millimetre reach the 100 km samples may lie from the origin)",
    "map.occupied_thresh": "predict / evaluate: p >= this reads occupied (a trinary YAML always says nav2's 0.65)",
    "map.free_thresh": "predict / evaluate: p <= this reads free where known (a trinary YAML always says 0.196)",
    "map.min_observed_fraction": "predict / evaluate: a cell is known when at least this share of its area was "
                                 "observed (0: no observation test); unknown cells are never free",
    "map.max_variance": "predict / evaluate: a cell whose predictive variance exceeds this is unknown (null: no "
                        "variance test)",
}


def setting_names(obj: Any = None, prefix: str = "") -> list[str]:
    """Every dotted setting name, in the order of the dataclasses."""
    obj = Settings() if obj is None else obj
    names: list[str] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            names += setting_names(value, f"{prefix}{f.name}.")
        else:
            names.append(f"{prefix}{f.name}")
    return names


def help_of(dotted: str) -> str:
    """What a setting means: the help its field carries (the reading settings, which are also flags),
    else ``HELP``."""
    *sections, name = dotted.split(".")
    obj: Any = Settings()
    for section in sections:
        obj = getattr(obj, section)
    field_help = next((f.metadata.get("help") for f in dataclasses.fields(obj) if f.name == name), None)
    return field_help if field_help else HELP[dotted]


def default_of(dotted: str) -> Any:
    return _get(Settings(), dotted)


def describe_settings(settings: "Settings | None" = None) -> str:
    """Every setting as commented YAML: what it means, its range, and its value (the defaults unless
    ``settings`` is given). The text is itself a valid ``--config`` file."""
    values = (settings or Settings()).to_dict()
    lines = ["# abhm settings" + ("" if settings else ", each with its default")
             + ". Copy, edit, pass with --config FILE.yaml.",
             "# Precedence: defaults < --config FILE.yaml < ABHM_<SECTION>_<KEY> environment < command-line flags.",
             "# Every value is checked (finite, in its range) before any input is read; unknown keys are refused."]

    def emit(node: Mapping[str, Any], prefix: str, depth: int) -> None:
        for key, value in node.items():
            dotted = f"{prefix}{key}"
            indent = "  " * depth
            if isinstance(value, Mapping):
                lines.append(f"{indent}{key}:")
                emit(value, f"{dotted}.", depth + 1)
                continue
            rule = RULES.get(dotted)
            limits = ""
            if rule is not None:
                limits = f" ({'one of ' + ', '.join(rule.choices) if rule.choices else rule.describe()})"
            lines.extend(textwrap.wrap(f"{help_of(dotted)}{limits}", 104, initial_indent=f"{indent}# ",
                                       subsequent_indent=f"{indent}#   "))
            text = yaml.safe_dump({key: value}, default_flow_style=True, width=1000).strip()[1:-1]
            lines.append(f"{indent}{text}")

    emit(values, "", 0)
    return "\n".join(lines) + "\n"


def _get(settings: Any, dotted: str) -> Any:
    value = settings
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def _numbers(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted name, value) of every number in the settings, list items included."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _numbers(value, f"{prefix}{f.name}.")
        elif isinstance(value, list):
            yield from ((f"{prefix}{f.name}", v) for v in value if isinstance(v, (int, float)))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield f"{prefix}{f.name}", value


def parse_holdout(spec: str, source: str | None = "--holdout") -> tuple[float, int] | None:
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
        if value is None:  # e.g. a setting that was optional in an earlier abhm (ros.scan_topic)
            return []
        if isinstance(value, str):
            value = [v for v in value.replace(",", " ").split() if v]
        if not isinstance(value, (list, tuple)):
            raise UsageError(where, f"expected a list, got {_shown(value)}")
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
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if annotation is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if annotation is str:
            if not isinstance(value, (str, int, float)) or isinstance(value, bool):
                raise ValueError
            return str(value)
    except (TypeError, ValueError, OverflowError):
        kind = getattr(annotation, "__name__", annotation)
        raise UsageError(where, f"{_shown(value)} is not a valid {kind}") from None
    return value


def _shown(value: Any, limit: int = 80) -> str:
    """A value in a one-line message: its repr, clipped (a YAML value is bounded: abhm_cli/input_files.py)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


# Settings older versions wrote and this one no longer has: ignored in stored settings (a model file's,
# a build directory's config.yaml), refused with the reason when a user gives them.
RETIRED = {
    "train.neighbour_refresh": "removed in 0.2: the neighbour lists are rebuilt whenever a hinge has moved "
                               "beyond its slack, so every step is exact",
}


def _merge(target: Any, data: Mapping[str, Any], source: str, prefix: str, stored: bool = False) -> None:
    if not isinstance(data, Mapping):
        raise UsageError(source, f"{prefix or 'top level'} must be a mapping")
    names = {f.name for f in dataclasses.fields(target)}
    for key, value in data.items():
        where = f"{prefix}{key}"
        if where in RETIRED:
            if stored:
                continue
            raise UsageError(source, f"setting {where!r} was {RETIRED[where]}; delete it")
        if key not in names:
            near = difflib.get_close_matches(str(key), sorted(names), n=1)
            hint = f" (did you mean '{prefix}{near[0]}'?)" if near else f"; known: {', '.join(sorted(names))}"
            raise UsageError(source, f"unknown setting {where!r}{hint}")
        current = getattr(target, key)
        if dataclasses.is_dataclass(current):
            _merge(current, value, source, prefix=f"{where}.", stored=stored)
        else:
            try:
                setattr(target, key, _coerce(value, _field_type(target, key), f"{source}: {where}"))
            except UsageError as exc:
                rule = RULES.get(where)
                if rule is None:
                    raise
                allowed = f"one of {', '.join(rule.choices)}" if rule.choices else rule.describe()
                raise UsageError(exc.path, f"{exc.message}; it must be {allowed}") from None


def load_yaml(path: str | Path) -> dict[str, Any]:
    """A settings file: a regular file of at most MAX_YAML_BYTES, YAML of bounded size once its
    aliases are expanded (abhm_cli/input_files.py); InputError otherwise."""
    p = Path(path)
    raw = read_small(p, "a settings file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(p, f"not UTF-8 text: {exc.reason}") from None
    data = load_yaml_text(text, p) or {}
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


KNOWN_VARIABLES = ("ABHM_DEBUG", "ABHM_MEMORY_LIMIT")


def environment_keys() -> list[str]:
    """Every ``ABHM_*`` variable abhm reads."""
    keys = list(KNOWN_VARIABLES)
    defaults = Settings()
    for section in dataclasses.fields(defaults):
        obj = getattr(defaults, section.name)
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                keys += [f"ABHM_{f.name}_{g.name}".upper() for g in dataclasses.fields(value)]
            else:
                keys.append(f"ABHM_{section.name}_{f.name}".upper())
    return keys


def unknown_environment(environ: Mapping[str, str] | None = None) -> list[str]:
    """A warning for each ``ABHM_*`` variable abhm does not read, naming the nearest known one."""
    environ = os.environ if environ is None else environ
    known = environment_keys()
    warnings = []
    for name in sorted(k for k in environ if k.startswith("ABHM_") and k not in known):
        near = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        hint = f" (did you mean {near[0]}?)" if near else ""
        warnings.append(f"environment variable {name} is not an abhm setting and is ignored{hint}")
    return warnings


def resolve_settings(
    config_file: str | Path | None = None,
    flags: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
    base: Mapping[str, Any] | None = None,
    labels: Mapping[str, str] | None = None,
) -> Settings:
    """defaults < base (e.g. a resumed run's settings) < YAML < environment < flags (dotted keys)."""
    settings = Settings()
    if base:
        _merge(settings, base, "stored settings", prefix="", stored=True)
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
    given = {k: v for k, v in (labels or {}).items() if (flags or {}).get(k) is not None}
    settings.validate(str(config_file) if config_file else None, given)
    return settings


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def changed_settings(old: Settings, new: Settings) -> list[tuple[str, Any, Any]]:
    """(dotted name, old value, new value) of every setting that differs."""
    a, b = flatten(old.to_dict()), flatten(new.to_dict())
    return [(k, a[k], b[k]) for k in a if a[k] != b[k]]


def dump_yaml(settings: Settings) -> str:
    return yaml.safe_dump(settings.to_dict(), sort_keys=False)
