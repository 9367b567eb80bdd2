"""The tiled model file: one ``model.npz`` holding every tile (spec: formats/model-npz.md, "Tiled models").

The same container as an untiled model (a zip of ``.npy`` entries and a JSON ``meta``, readable with
``numpy.load(path, allow_pickle=False)``), with ``meta["schema_version"] = 2``, a ``meta["tiles"]``
section and each tile's posterior under ``tiles/<i>_<j>/<array>``. It is written entry by entry (one
tile in memory at a time) and read lazily: ``numpy.load`` of a zip reads an entry only when asked.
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

TILED_SCHEMA_VERSION = 2
REQUIRED_META = ("schema_version", "abhm_version", "settings", "priors", "radius", "bounds", "inputs", "seed",
                 "model", "tiles")
REQUIRED_TILES = ("size", "margin", "origin", "tiles", "empty")


def entry(key: str, name: str) -> str:
    return f"tiles/{key}/{name}"


class TiledModelWriter:
    """``with TiledModelWriter(path) as w: w.add(name, array); ...; w.finish(meta)``: atomic."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._atomic = atomic_path(path)
        self._zip: zipfile.ZipFile | None = None

    def __enter__(self) -> "TiledModelWriter":
        tmp = self._atomic.__enter__()
        self._zip = zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True)
        return self

    def add(self, name: str, array: np.ndarray) -> None:
        assert self._zip is not None
        with self._zip.open(name + ".npy", "w", force_zip64=True) as handle:
            np.lib.format.write_array(handle, np.asanyarray(array), allow_pickle=False)

    def finish(self, meta: dict[str, Any]) -> None:
        self.add("meta", np.array(json.dumps({**meta, "schema_version": TILED_SCHEMA_VERSION}, sort_keys=True)))

    def __exit__(self, *exc: object) -> None:
        assert self._zip is not None
        self._zip.close()
        self._atomic.__exit__(*exc)  # type: ignore[arg-type]


def read_meta(path: Path) -> dict[str, Any] | None:
    """The ``meta`` of a model file, or None when it is not a readable zip with one (the untiled
    loader then says what is wrong)."""
    try:
        with zipfile.ZipFile(path) as archive, archive.open("meta.npy") as handle:
            meta = json.loads(str(np.lib.format.read_array(handle, allow_pickle=False)))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError):
        return None
    return meta if isinstance(meta, dict) else None


def is_tiled(path: Path) -> bool:
    if not path.is_file():
        return False
    meta = read_meta(path)
    return meta is not None and "tiles" in meta


def open_tiled(path: Path) -> tuple[Any, dict[str, Any]]:
    """The open ``NpzFile`` (lazy) and the checked ``meta`` of a tiled model."""
    meta = read_meta(path)
    if meta is None:
        raise InputError(path, "not a readable model file")
    if meta.get("schema_version", 0) > TILED_SCHEMA_VERSION:
        raise InputError(path, f"model schema {meta['schema_version']} is newer than this abhm reads "
                               f"({TILED_SCHEMA_VERSION})")
    tiles = meta.get("tiles")
    if any(k not in meta for k in REQUIRED_META) or not isinstance(tiles, dict) or any(k not in tiles for k in REQUIRED_TILES):
        raise InputError(path, "corrupt tiled model: missing metadata fields")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(path, f"not a readable model file ({exc})") from None
    names = set(data.files)
    for tile in tiles["tiles"]:
        missing = [n for n in POSTERIOR_ARRAYS if entry(tile["key"], n) not in names]
        if missing:
            data.close()
            raise InputError(path, f"corrupt tiled model: tile {tile['key']} lacks {', '.join(missing)}")
    return data, meta


def read_tile(path: Path, data: Any, key: str) -> dict[str, np.ndarray]:
    """The posterior arrays of one tile, checked like an untiled model's."""
    try:
        arrays = {name: data[entry(key, name)] for name in POSTERIOR_ARRAYS}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(path, f"corrupt tiled model: tile {key}: {exc}") from None
    m = arrays["position_mean"].shape
    if len(m) != 2 or m[1] != 2 or arrays["weight_mean"].shape[0] != m[0] or arrays["log_gamma_mean"].shape[0] != m[0]:
        raise InputError(path, f"corrupt tiled model: tile {key}: array shapes disagree")
    if not all(np.all(np.isfinite(a)) for a in arrays.values()):
        raise InputError(path, f"corrupt tiled model: tile {key}: non-finite posterior values")
    return arrays
