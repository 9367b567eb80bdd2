"""The model file: ``model.npz`` with posterior arrays and a JSON metadata entry (spec: formats/model-npz.md).

Written with ``numpy.savez_compressed``: every entry is a plain numeric array, and the metadata is a
0-d unicode array holding JSON, so it loads with ``numpy.load(path, allow_pickle=False)``.

Reading is bounded (``formats.npz_reader``): only the entries the spec names are read, the metadata
first (at most ``MAX_META_CHARS`` characters, ``MAX_META_DEPTH`` levels) and validated strictly;
its hinge and kernel counts then fix every array's dtype and shape, which are checked against the
zip and ``.npy`` headers before anything is decompressed. ``check_model`` is the one validation,
run by the writer too, so abhm never writes a model it would refuse to read.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.atomic import atomic_path
from abhm_cli.errors import InputError
from abhm_cli.formats.npz_reader import NpzError, NpzReader
from abhm_cli.limits import require_memory
from abhm_cli.model.abhm import POSTERIOR_ARRAYS
from abhm_cli.observation import ObservationRecord

SCHEMA_VERSION = 2
# Schema 2: per-hinge ``hinge_radius`` and ``hinge_spacing`` (meta ``priors_spacing``), the observation
# record (``observed_runs``, meta ``observation``) and ``frame_id``; schema 1 files still load, with one
# radius and spacing for every hinge and no record (abhm_cli/publish.py says what predict does then).
RECORD_SCHEMA = 2
REQUIRED_META = ("schema_version", "abhm_version", "settings", "priors", "radius", "bounds", "inputs", "seed",
                 "model", "training")
PRIOR_KEYS = ("weight_mean", "weight_var", "gamma_shape", "gamma_rate", "position_var", "lengthscale")
MAX_META_CHARS = 1 << 20
MAX_META_DEPTH = 32
MAX_ELBO_ROWS = 10_000_000
# Means and standard deviations beyond these overflow float32 arithmetic in predict (std^2, exp).
MAX_MAGNITUDE = 1e15
MAX_LOG_GAMMA = 80.0
# Hinges further than this many (prior position std + radius) from where they started flew apart.
MAX_DRIFT = 20.0
# Bytes held per stored byte while a model is loaded and rebuilt (arrays, parameters, tables).
LOAD_FACTOR = 4


def save_model(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    entries = {name: np.asarray(value) for name, value in arrays.items()}
    meta = {"schema_version": SCHEMA_VERSION, **meta}
    check_model(entries, meta)
    entries["meta"] = np.array(json.dumps(meta, sort_keys=True))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **entries)


def load_model(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a directory, expected a model.npz file")
    try:
        with NpzReader(path) as npz:
            return _read(npz, path)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    except NpzError as exc:
        raise InputError(path, f"corrupt model: {exc}") from None
    except ValueError as exc:
        raise InputError(path, f"corrupt model: {exc}") from None


def _read(npz: NpzReader, path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    if not npz.has("meta"):
        raise InputError(path, "not an abhm model: no 'meta' entry")
    meta = npz.read_json("meta", max_chars=MAX_META_CHARS, max_depth=MAX_META_DEPTH)
    if isinstance(meta, dict) and meta.get("layout") == "tiled":  # hook: tiles (issue 11)
        raise InputError(path, "is a tiled model (formats/model-npz.md, Tiled models): open it with "
                               "pipeline.open_model")
    check_meta(meta)
    if meta["schema_version"] > SCHEMA_VERSION:
        raise InputError(path, f"model schema {meta['schema_version']} is newer than this abhm reads ({SCHEMA_VERSION})")
    return read_arrays(npz, meta, path), meta


def read_arrays(npz: NpzReader, meta: dict[str, Any], path: Path, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays ``expected_arrays(meta)`` names (entry ``prefix + name``), each header checked
    against the spec before any data is decompressed, the total against the memory budget, then the
    values (``check_arrays``). A tiled model reads each tile so, under its prefix."""
    expected = expected_arrays(meta)
    missing = [name for name in expected if not npz.has(prefix + name) and name not in OPTIONAL_ARRAYS]
    if missing:
        raise ValueError(f"missing arrays {', '.join(prefix + m for m in missing)}")
    present = [name for name in expected if npz.has(prefix + name)]
    headers = {name: npz.header(prefix + name) for name in present}
    for name in present:  # shapes and dtypes first, before any data is decompressed
        dtype, shape = expected[name]
        header = headers[name]
        if header.dtype != np.dtype(dtype):
            raise ValueError(f"array {prefix + name!r} is {header.dtype}, the spec says {np.dtype(dtype)}")
        if len(shape) != len(header.shape) or any(e is not None and e != s for e, s in zip(shape, header.shape)):
            raise ValueError(f"array {prefix + name!r} has shape {header.shape}, but the model has "
                             f"{meta['model']['hinges']} hinges x {meta['model']['kernels_per_hinge']} kernels "
                             f"(expected {_shape_text(shape)})")
    if "elbo" in headers and headers["elbo"].shape[0] > _max_elbo_rows(meta):
        raise ValueError(f"array {prefix + 'elbo'!r} has {headers['elbo'].shape[0]} rows for "
                         f"{meta['training'].get('steps')} steps")
    total = sum(h.nbytes for h in headers.values())
    require_memory(total * LOAD_FACTOR, f"loading this model ({meta['model']['hinges']} hinges)",
                   "use a machine with more memory", path=path, error=InputError)
    arrays = {name: npz.read(prefix + name) for name in present}
    arrays.setdefault("held_out_scans", np.zeros(0, dtype=np.int64))
    arrays.setdefault("elbo", np.zeros((0, 4), dtype=np.float64))
    check_arrays(arrays, meta)
    return arrays


OPTIONAL_ARRAYS = ("held_out_scans", "elbo")  # observed_runs is required where meta has observation


def _largest_position_std(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> float:
    """The largest prior position std of any hinge: the priors scale with each hinge's spacing."""
    std = math.sqrt(meta["priors"]["position_var"])
    if "hinge_spacing" in arrays and arrays["hinge_spacing"].size:
        std *= float(arrays["hinge_spacing"].max()) / float(meta["priors_spacing"])
    return std


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _max_elbo_rows(meta: dict[str, Any]) -> int:
    steps = meta["training"].get("steps")
    return int(steps) + 1 if _is_int(steps) and steps >= 0 else MAX_ELBO_ROWS


def expected_arrays(meta: dict[str, Any]) -> dict[str, tuple[str, tuple[int | None, ...]]]:
    """dtype and shape of every array the spec names, from the model's own dimensions."""
    m, r = meta["model"]["hinges"], meta["model"]["kernels_per_hinge"]
    out: dict[str, tuple[str, tuple[int | None, ...]]] = {
        "position_mean": ("float32", (m, 2)),
        "position_std": ("float32", (m, 2)),
        "prior_positions": ("float32", (m, 2)),
        "log_gamma_mean": ("float32", (m, r, 2)),
        "log_gamma_std": ("float32", (m, r, 2)),
        "weight_mean": ("float32", (m, r)),
        "weight_std": ("float32", (m, r)),
        "bias": ("float32", (2,)),
        "held_out_scans": ("int64", (meta["holdout"]["scans"],) if "holdout" in meta else (None,)),
        "elbo": ("float64", (None, 4)),
    }
    if meta["schema_version"] >= 2:
        out["hinge_radius"] = ("float32", (m,))
        out["hinge_spacing"] = ("float32", (m,))
    if isinstance(meta.get("observation"), dict):
        out["observed_runs"] = ("int32", (meta["observation"]["runs"], 3))
    assert set(POSTERIOR_ARRAYS) <= set(out)
    return out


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
        Settings.from_dict(meta["settings"], source="settings")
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


def check_model(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Raise ValueError naming what makes ``arrays`` + ``meta`` a model abhm must not use."""
    check_meta(meta)
    check_arrays(arrays, meta)


def check_arrays(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """``check_model`` for metadata already checked (a tiled model checks its meta once, its tiles
    one by one)."""
    for name, (dtype, shape) in expected_arrays(meta).items():
        if name not in arrays:
            if name in OPTIONAL_ARRAYS:
                continue
            raise ValueError(f"missing array {name!r}")
        a = np.asarray(arrays[name])
        if a.dtype != np.dtype(dtype):
            raise ValueError(f"array {name!r} is {a.dtype}, the spec says {np.dtype(dtype)}")
        if len(shape) != a.ndim or any(e is not None and e != s for e, s in zip(shape, a.shape)):
            raise ValueError(f"array {name!r} has shape {a.shape}, expected {_shape_text(shape)}")
    for name in POSTERIOR_ARRAYS:
        a = arrays[name]
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite values in {name}")
        if float(np.max(np.abs(a), initial=0.0)) > MAX_MAGNITUDE:
            raise ValueError(f"{name} holds values beyond {MAX_MAGNITUDE:g}")
    for name in ("position_std", "log_gamma_std", "weight_std"):
        if np.any(arrays[name] < 0):
            raise ValueError(f"negative standard deviations in {name}")
    for name in ("hinge_radius", "hinge_spacing"):
        if name in arrays and not (np.all(np.isfinite(arrays[name])) and np.all(arrays[name] > 0)
                                   and float(arrays[name].max(initial=0.0)) <= MAX_MAGNITUDE):
            raise ValueError(f"{name} must hold finite lengths > 0")
    if arrays["bias"][1] < 0:
        raise ValueError("negative standard deviation of the bias")
    if float(np.max(arrays["log_gamma_mean"], initial=0.0)) > MAX_LOG_GAMMA:
        raise ValueError(f"log_gamma_mean beyond {MAX_LOG_GAMMA:g} (lengthscales of less than 1e-17 m)")
    drift = float(np.max(np.abs(arrays["position_mean"].astype(np.float64) - arrays["prior_positions"]), initial=0.0))
    allowed = MAX_DRIFT * (_largest_position_std(arrays, meta) + meta["radius"])
    if drift > allowed:
        raise ValueError(f"hinges moved up to {drift:.3g} m from where they started (more than {allowed:.3g} m)")
    held = arrays.get("held_out_scans")
    if held is not None and held.size and int(held.min()) < 0:
        raise ValueError("negative held-out scan indices")
    if "observation" in meta:
        record = ObservationRecord(float(meta["observation"]["resolution"]), np.asarray(arrays["observed_runs"]))
        record.validate()
        if record.cells != meta["observation"]["cells"]:
            raise ValueError(f"observed_runs hold {record.cells} cells, the metadata says {meta['observation']['cells']}")
