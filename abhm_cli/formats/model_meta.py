"""The metadata of a model file (``meta`` in formats/model-npz.md), typed.

``check_meta`` validates the JSON object as read, field by field, before any array is read;
``ModelMeta.from_dict`` then gives it its types, and ``ModelMeta.to_dict`` is the JSON that is
written: the spec's keys, unchanged. The fields a schema 1 file lacks (``priors_spacing``,
``observation``, ``frame_id``) are None and stay absent from its ``to_dict``, so it reads back as it was.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from abhm_cli.config import MAX_ITERATIONS, MAX_LENGTH
from abhm_cli.model.priors import Priors

SCHEMA_VERSION = 2
# Schema 2: per-hinge ``hinge_radius`` and ``hinge_spacing`` (meta ``priors_spacing``), the observation
# record (``observed_runs``, meta ``observation``) and ``frame_id``; schema 1 files still load, with one
# radius and spacing for every hinge and no record (abhm_cli/publish.py says what predict does then).
RECORD_SCHEMA = 2
REQUIRED_META = ("schema_version", "abhm_version", "settings", "priors", "radius", "bounds", "inputs", "seed",
                 "model", "training")
PRIOR_KEYS = ("weight_mean", "weight_var", "gamma_shape", "gamma_rate", "position_var", "lengthscale")

Bounds = tuple[float, float, float, float]


@dataclass(frozen=True)
class StoredInput:
    """One input file of the build (meta ``inputs``)."""

    name: str
    path: str
    format: str
    sha256: str


@dataclass(frozen=True)
class Holdout:
    spec: str = "none"
    scans: int = 0           # held-out scans: the entries of ``held_out_scans``


@dataclass(frozen=True)
class ModelShape:
    """Meta ``model``: M, R and how the model was trained."""

    hinges: int
    kernels_per_hinge: int
    aggregated: bool
    learn_positions: bool
    learn_lengthscales: bool


@dataclass(frozen=True)
class TrainingRecord:
    """Meta ``training``: what the run did (None where a file does not say)."""

    steps: int | None = None
    seconds: float | None = None
    resumed_from: int | None = None
    samples: int | None = None
    train_samples: int | None = None
    occupied: int | None = None
    free: int | None = None
    final_elbo_per_point: float | None = None
    sample_stats: dict[str, Any] = field(default_factory=dict)   # samples.SampleStats.to_dict()


@dataclass(frozen=True)
class ObservationSummary:
    """Meta ``observation`` (schema 2): the record's grid and size (observation.ObservationRecord.summary)."""

    resolution: float
    runs: int
    cells: int
    area_m2: float | None = None
    rule: str | None = None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ObservationSummary":
        return cls(float(data["resolution"]), int(data["runs"]), int(data["cells"]),
                   data.get("area_m2"), data.get("rule"))


@dataclass(frozen=True)
class ModelMeta:
    abhm_version: str
    settings: dict[str, Any]          # the effective settings as stored (config.yaml's form)
    priors: Priors
    radius: float
    bounds: Bounds                    # hinge placement
    inputs: list[StoredInput]
    seed: int
    model: ModelShape
    training: TrainingRecord
    holdout: Holdout | None = None    # None: the file says nothing (no hold-out)
    data_bounds: Bounds | None = None  # the training samples' extent
    priors_spacing: float | None = None  # schema 2
    observation: ObservationSummary | None = None  # schema 2
    frame_id: str | None = None       # schema 2
    schema_version: int = SCHEMA_VERSION

    @property
    def held_out(self) -> int:
        return self.holdout.scans if self.holdout is not None else 0

    @property
    def raster_bounds(self) -> Bounds:
        """What ``predict`` rasters by default: the training data's extent (the hinges' where unknown)."""
        return self.data_bounds if self.data_bounds is not None else self.bounds

    @property
    def spacing_of_priors(self) -> float:
        """The spacing ``priors`` are stated for (schema 1: the hinge spacing of the settings)."""
        if self.priors_spacing is not None:
            return self.priors_spacing
        return float(self.settings["model"]["hinge_spacing"])

    def to_dict(self) -> dict[str, Any]:
        """The JSON of formats/model-npz.md (only the keys this metadata has)."""
        out: dict[str, Any] = {
            "schema_version": self.schema_version, "abhm_version": self.abhm_version, "settings": self.settings,
            "priors": self.priors.to_dict(), "radius": self.radius, "bounds": list(self.bounds),
            "inputs": [asdict(i) for i in self.inputs], "seed": self.seed, "model": asdict(self.model),
            "training": asdict(self.training),
        }
        optional: dict[str, Any] = {
            "holdout": asdict(self.holdout) if self.holdout is not None else None,
            "data_bounds": list(self.data_bounds) if self.data_bounds is not None else None,
            "priors_spacing": self.priors_spacing,
            "observation": asdict(self.observation) if self.observation is not None else None,
            "frame_id": self.frame_id,
        }
        out.update({k: v for k, v in optional.items() if v is not None})
        return out

    @classmethod
    def from_dict(cls, meta: dict[str, Any]) -> "ModelMeta":
        """Typed metadata from JSON that passed ``check_meta``."""
        training = meta["training"]
        observation = meta.get("observation")
        return cls(
            schema_version=meta["schema_version"], abhm_version=meta["abhm_version"], settings=meta["settings"],
            priors=Priors(**{k: float(meta["priors"][k]) for k in PRIOR_KEYS}), radius=float(meta["radius"]),
            bounds=_bounds(meta["bounds"]),
            inputs=[StoredInput(i["name"], i["path"], i["format"], i["sha256"]) for i in meta["inputs"]],
            seed=meta["seed"], model=ModelShape(**{k: meta["model"][k] for k in (
                "hinges", "kernels_per_hinge", "aggregated", "learn_positions", "learn_lengthscales")}),
            training=TrainingRecord(**{k: training[k] for k in TRAINING_KEYS if k in training}),
            holdout=Holdout(meta["holdout"]["spec"], meta["holdout"]["scans"]) if "holdout" in meta else None,
            data_bounds=_bounds(meta["data_bounds"]) if "data_bounds" in meta else None,
            priors_spacing=float(meta["priors_spacing"]) if "priors_spacing" in meta else None,
            observation=ObservationSummary.from_dict(observation) if isinstance(observation, dict) else None,
            frame_id=meta.get("frame_id"),
        )


TRAINING_KEYS = tuple(TrainingRecord.__dataclass_fields__)


def _bounds(value: list[float]) -> Bounds:
    xmin, ymin, xmax, ymax = (float(v) for v in value)
    return xmin, ymin, xmax, ymax


# -- validation --------------------------------------------------------------------------------
def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: Any) -> bool:
    return _is_number(value) and math.isfinite(value)


def _box(value: Any, name: str, strict: bool) -> None:
    if not (isinstance(value, list) and len(value) == 4 and all(_finite(v) for v in value)):
        raise ValueError(f"{name} must be four finite numbers [xmin, ymin, xmax, ymax], not {_brief(value)}")
    xmin, ymin, xmax, ymax = value
    if (xmin >= xmax or ymin >= ymax) if strict else (xmin > xmax or ymin > ymax):
        raise ValueError(f"{name} {value} are not ordered (xmin < xmax, ymin < ymax)")


def _brief(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def check_meta(meta: Any) -> None:
    """Raise ValueError naming the first field of the metadata that is missing or malformed."""
    if not isinstance(meta, dict):
        raise ValueError("metadata is not a JSON object")
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"metadata lacks {', '.join(missing)}")
    version = meta["schema_version"]
    if not _is_int(version) or version < 1:
        raise ValueError(f"schema_version must be an integer >= 1, not {_brief(version)}")
    if not isinstance(meta["abhm_version"], str):
        raise ValueError("abhm_version must be a string")
    if not isinstance(meta["settings"], dict):
        raise ValueError("settings must be a mapping")
    from abhm_cli.config import Settings
    from abhm_cli.errors import AbhmError

    try:
        settings = Settings.from_dict(meta["settings"], source="settings")
    except AbhmError as exc:
        raise ValueError(f"stored {exc.line()}") from None
    priors = meta["priors"]
    if not isinstance(priors, dict) or any(k not in priors or not _finite(priors[k]) for k in PRIOR_KEYS):
        raise ValueError(f"priors must hold finite {', '.join(PRIOR_KEYS)}")
    for key in ("weight_var", "gamma_shape", "gamma_rate", "position_var", "lengthscale"):
        if priors[key] <= 0:
            raise ValueError(f"priors.{key} must be positive, not {priors[key]!r}")
    if not (_finite(meta["radius"]) and meta["radius"] > 0):
        raise ValueError(f"radius must be a finite number > 0, not {_brief(meta['radius'])}")
    if version >= 2 and not (_finite(meta.get("priors_spacing")) and meta["priors_spacing"] > 0):
        raise ValueError(f"priors_spacing must be a finite number > 0, not {_brief(meta.get('priors_spacing'))}")
    _box(meta["bounds"], "bounds", strict=True)
    if "data_bounds" in meta:
        _box(meta["data_bounds"], "data_bounds", strict=False)
    if not (isinstance(meta["inputs"], list)
            and all(isinstance(i, dict) and all(isinstance(i.get(k), str) for k in ("name", "path", "format", "sha256"))
                    for i in meta["inputs"])):
        raise ValueError("inputs must be a list of {name, path, format, sha256} strings")
    if not (_is_int(meta["seed"]) and meta["seed"] >= 0):
        raise ValueError(f"seed must be an integer >= 0, not {_brief(meta['seed'])}")
    holdout = meta.get("holdout", {"spec": "none", "scans": 0})
    if not (isinstance(holdout, dict) and isinstance(holdout.get("spec"), str) and _is_int(holdout.get("scans"))
            and holdout["scans"] >= 0):
        raise ValueError("holdout must hold a spec string and a count of scans >= 0")
    model = meta["model"]
    if not isinstance(model, dict):
        raise ValueError("model must be a mapping")
    for key in ("hinges", "kernels_per_hinge"):
        if not (_is_int(model.get(key)) and model[key] >= 1):
            raise ValueError(f"model.{key} must be an integer >= 1, not {_brief(model.get(key))}")
    for key in ("aggregated", "learn_positions", "learn_lengthscales"):
        if not isinstance(model.get(key), bool):
            raise ValueError(f"model.{key} must be true or false, not {_brief(model.get(key))}")
    training = meta["training"]
    if not isinstance(training, dict):
        raise ValueError("training must be a mapping")
    if version >= RECORD_SCHEMA:
        for key in ("observation", "frame_id"):
            if key not in meta:
                raise ValueError(f"metadata lacks {key} (schema {version})")
    if "frame_id" in meta and not (isinstance(meta["frame_id"], str) and meta["frame_id"]):
        raise ValueError(f"frame_id must be a frame name, not {_brief(meta['frame_id'])}")
    if "observation" in meta:
        observation = meta["observation"]
        if not isinstance(observation, dict):
            raise ValueError("observation must be a mapping")
        if not (_finite(observation.get("resolution")) and observation["resolution"] > 0):
            raise ValueError(f"observation.resolution must be a finite number > 0, not "
                             f"{_brief(observation.get('resolution'))}")
        for key in ("runs", "cells"):
            if not (_is_int(observation.get(key)) and observation[key] >= 0):
                raise ValueError(f"observation.{key} must be an integer >= 0, not {_brief(observation.get(key))}")
    for key in ("steps", "samples", "train_samples"):
        if key in training and not (_is_int(training[key]) and training[key] >= 0):
            raise ValueError(f"training.{key} must be an integer >= 0, not {_brief(training[key])}")
    if training.get("seconds") is not None and not (_finite(training["seconds"]) and training["seconds"] >= 0):
        raise ValueError(f"training.seconds must be a number >= 0, not {_brief(training['seconds'])}")
    _check_against_settings(meta, settings)


# Coordinates as the samples may reach them (inputs.MAX_COORDINATE), with float32 rounding.
_REACH = MAX_LENGTH * (1 + 1e-6)


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def _check_against_settings(meta: dict[str, Any], settings: Any) -> None:
    """What the stored settings fix of the metadata: the priors, the kernel radius, the model's shape,
    the steps, the observation grid, and the extent of the data (no sample lies more than 100 km from
    the origin, the hinges are placed over it with ``model.bounds_margin``). Everything that sizes a
    read or a raster is bounded here by the settings, which are validated (``config.RULES``)."""
    from abhm_cli.model.priors import derive_priors

    model_settings = settings.model
    spacing = meta.get("priors_spacing", model_settings.hinge_spacing)
    if not _close(spacing, model_settings.hinge_spacing):
        raise ValueError(f"priors_spacing {spacing!r} is not the stored model.hinge_spacing "
                         f"{model_settings.hinge_spacing!r}")
    derived = derive_priors(model_settings.priors, model_settings.hinge_spacing).to_dict()
    for key in PRIOR_KEYS:
        if not _close(meta["priors"][key], derived[key]):
            raise ValueError(f"priors.{key} {meta['priors'][key]!r} is not the {derived[key]!r} the stored settings "
                             "give")
    aggregated = model_settings.aggregation_lengthscales
    shape = {"kernels_per_hinge": max(1, len(aggregated)), "aggregated": bool(aggregated),
             "learn_positions": model_settings.learn_positions,
             "learn_lengthscales": model_settings.learn_lengthscales and not aggregated}
    for key, value in shape.items():
        if meta["model"][key] != value:
            raise ValueError(f"model.{key} {_brief(meta['model'][key])} is not the {value!r} the stored settings give")
    # the largest radius a hinge can have: open-space hinges, surface ones (their spacing scales it), aggregated
    scale = max(1.0, model_settings.surface_spacing / model_settings.hinge_spacing)
    largest = model_settings.cutoff * max([derived["lengthscale"] * scale, *aggregated])
    if meta["radius"] > largest * (1 + 1e-6):
        raise ValueError(f"radius {meta['radius']!r} is more than the {largest:.6g} m the stored settings give "
                         f"(model.cutoff x the largest lengthscale)")
    steps = meta["training"].get("steps")
    iterations = settings.train.iterations
    if steps is not None and steps > (iterations if iterations is not None else MAX_ITERATIONS):
        raise ValueError(f"training.steps {steps} is more than the stored train.iterations "
                         f"{iterations if iterations is not None else MAX_ITERATIONS}")
    observation = meta.get("observation")
    if isinstance(observation, dict) and observation["resolution"] != settings.observation.resolution:
        raise ValueError(f"observation.resolution {observation['resolution']!r} is not the stored "
                         f"observation.resolution {settings.observation.resolution!r}")
    margin = model_settings.bounds_margin
    if "data_bounds" in meta:
        data = meta["data_bounds"]
        if any(abs(v) > _REACH for v in data):
            raise ValueError(f"data_bounds {data} reach more than {MAX_LENGTH:g} m from the origin, where no "
                             f"sample lies")
        bounds = meta["bounds"]
        tolerance = 1e-6 * (max(abs(v) for v in [*data, *bounds]) + margin) + 1e-6
        inside = all(bounds[i] <= data[i] + tolerance and data[i + 2] <= bounds[i + 2] + tolerance for i in (0, 1))
        near = all(bounds[i] >= data[i] - margin - tolerance and bounds[i + 2] <= data[i + 2] + margin + tolerance
                   for i in (0, 1))
        if not (inside and near):
            raise ValueError(f"bounds {bounds} are not data_bounds {data} widened by the stored "
                             f"model.bounds_margin {margin:g} m")
    elif any(abs(v) > _REACH + margin for v in meta["bounds"]):
        raise ValueError(f"bounds {meta['bounds']} reach more than {MAX_LENGTH:g} m (+ model.bounds_margin) from "
                         f"the origin, where no sample lies")
