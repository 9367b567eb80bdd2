"""The model file: ``model.npz`` with posterior arrays and a JSON metadata entry (spec: formats/model-npz.md).

Loads with ``numpy.load(path, allow_pickle=False)``: every entry is a plain numeric array, and the
metadata is a 0-d unicode array holding JSON.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.atomic import atomic_path
from abhm_cli.errors import InputError
from abhm_cli.model.abhm import POSTERIOR_ARRAYS

SCHEMA_VERSION = 1
REQUIRED_META = ("schema_version", "abhm_version", "settings", "priors", "radius", "bounds", "inputs", "seed")


def save_model(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    entries = {name: np.asarray(value) for name, value in arrays.items()}
    entries["meta"] = np.array(json.dumps({"schema_version": SCHEMA_VERSION, **meta}, sort_keys=True))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **entries)


def load_model(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a directory, expected a model.npz file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(path, f"not a readable model file ({exc.__class__.__name__}: {exc})") from None
    if "meta" not in arrays:
        raise InputError(path, "not an abhm model: no 'meta' entry")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"corrupt metadata: {exc}") from None
    if not isinstance(meta, dict) or any(k not in meta for k in REQUIRED_META):
        raise InputError(path, "corrupt metadata: missing fields")
    if meta["schema_version"] > SCHEMA_VERSION:
        raise InputError(path, f"model schema {meta['schema_version']} is newer than this abhm reads ({SCHEMA_VERSION})")
    missing = [name for name in POSTERIOR_ARRAYS if name not in arrays]
    if missing:
        raise InputError(path, f"corrupt model: missing arrays {', '.join(missing)}")
    m = arrays["position_mean"].shape
    if len(m) != 2 or m[1] != 2 or arrays["weight_mean"].shape[0] != m[0] or arrays["log_gamma_mean"].shape[0] != m[0]:
        raise InputError(path, "corrupt model: array shapes disagree")
    if not all(np.all(np.isfinite(arrays[name])) for name in POSTERIOR_ARRAYS):
        raise InputError(path, "corrupt model: non-finite posterior values")
    return arrays, meta
