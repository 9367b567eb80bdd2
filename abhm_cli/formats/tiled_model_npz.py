"""The tiled model file: one ``model.npz`` holding every tile (spec: formats/model-npz.md, "Tiled models").

The container of an untiled model (a zip of ``.npy`` entries and a JSON ``meta``, readable with
``numpy.load(path, allow_pickle=False)``) with ``meta["schema_version"] = 3``, ``meta["layout"] =
"tiled"``, a ``meta["tiles"]`` section and each tile's posterior under ``tiles/<i>_<j>/<array>``: the
arrays of an untiled schema 2 model. An abhm that reads only schema 2 refuses the file as newer.

Written entry by entry (one tile in memory at a time) and read lazily, one tile when asked, through
the bounded reader of untiled models (``formats.npz_reader``, ``model_npz.read_arrays``): every
tile's arrays are checked against the spec and its own hinge count before they are decompressed,
and their values as an untiled model's (``model_npz.check_arrays``).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.atomic import atomic_path
from abhm_cli.errors import InputError
from abhm_cli.formats.model_meta import SCHEMA_VERSION, ModelMeta, check_meta
from abhm_cli.formats.model_npz import LOAD_FACTOR, MAX_META_DEPTH, check_arrays, read_arrays
from abhm_cli.formats.npz_reader import NpzError, NpzReader
from abhm_cli.limits import require_memory
from abhm_cli.model.abhm import HINGE_ARRAYS, POSTERIOR_ARRAYS
from abhm_cli.observation import ObservationRecord

TILED_SCHEMA_VERSION = 3     # 3: the tiled layout; its tiles hold schema 2 arrays
LAYOUT = "tiled"
TILE_ARRAYS = (*POSTERIOR_ARRAYS, *HINGE_ARRAYS, "elbo")
MAX_TILES = 50_000
MAX_TILED_META_CHARS = 1 << 24          # about 300 characters of metadata per tile
_KEY = re.compile(r"-?\d{1,9}_-?\d{1,9}")


def entry(key: str, name: str) -> str:
    return f"tiles/{key}/{name}"


def tile_view(meta: dict[str, Any], tile: dict[str, Any]) -> ModelMeta:
    """One tile as the untiled checks see a model (``model_npz.expected_arrays``, ``check_arrays``):
    a schema 2 model of the tile's hinges, steps and hinge bounds, with the map's priors and radius;
    no hold-out or observation record of its own (the map's are stored once, at the top level)."""
    view = {key: value for key, value in meta.items() if key not in ("holdout", "observation", "tiles", "layout")}
    return ModelMeta.from_dict({**view, "schema_version": SCHEMA_VERSION, "bounds": tile["hinge_bounds"],
                                "model": {**meta["model"], "hinges": tile["hinges"]},
                                "training": {"steps": tile["steps"]}})


# -- writing ------------------------------------------------------------------------------------------
class TiledModelWriter:
    """Entries of a tiled model in an open zip; see ``write_tiled_model``."""

    def __init__(self, archive: zipfile.ZipFile) -> None:
        self._zip = archive
        self.finished = False

    def add(self, name: str, array: np.ndarray) -> None:
        with self._zip.open(name + ".npy", "w", force_zip64=True) as handle:
            np.lib.format.write_array(handle, np.asanyarray(array), allow_pickle=False)

    def add_tile(self, key: str, arrays: dict[str, np.ndarray], view: ModelMeta) -> None:
        """One tile's arrays, checked as ``read_tile`` will check them (``view``: ``tile_view``)."""
        chosen = {name: np.asarray(arrays[name]) for name in TILE_ARRAYS}
        check_arrays(chosen, view)
        for name, array in chosen.items():
            self.add(entry(key, name), array)

    def finish(self, meta: dict[str, Any]) -> None:
        meta = {**meta, "schema_version": TILED_SCHEMA_VERSION, "layout": LAYOUT}
        check_tiled_meta(meta)  # never write a file the reader refuses
        self.add("meta", np.array(json.dumps(meta, sort_keys=True)))
        self.finished = True


@contextlib.contextmanager
def write_tiled_model(path: Path) -> Iterator[TiledModelWriter]:
    """``with write_tiled_model(path) as w: w.add_tile(...); ...; w.finish(meta)``: atomic (joins an
    active ``OutputSet``); nothing is written unless ``finish`` ran."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
            writer = TiledModelWriter(archive)
            yield writer
        if not writer.finished:
            raise RuntimeError("a tiled model without its meta")


# -- validation -----------------------------------------------------------------------------------
def _positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def _count(value: Any, low: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def check_tiled_meta(meta: Any) -> None:
    """Raise ValueError naming the first field of a tiled model's metadata that is missing or malformed."""
    check_meta(meta)  # every key of an untiled model, checked the same way
    if meta.get("layout") != LAYOUT:
        raise ValueError(f"layout must be {LAYOUT!r}, not {meta.get('layout')!r}")
    if meta["schema_version"] != TILED_SCHEMA_VERSION:
        raise ValueError(f"a tiled model has schema_version {TILED_SCHEMA_VERSION}, not {meta['schema_version']!r}")
    section = meta.get("tiles")
    if not isinstance(section, dict):
        raise ValueError("tiles must be a mapping")
    for key in ("size", "margin"):
        if not _positive(section.get(key)):
            raise ValueError(f"tiles.{key} must be a finite number > 0, not {section.get(key)!r}")
    if section["size"] < section["margin"]:
        raise ValueError("tiles.size must be at least tiles.margin")
    origin = section.get("origin")
    if not (isinstance(origin, list) and len(origin) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)):
        raise ValueError("tiles.origin must be two finite numbers")
    empty = section.get("empty")
    if not (isinstance(empty, dict) and isinstance(empty.get("occupancy"), float) and 0 <= empty["occupancy"] <= 1
            and isinstance(empty.get("variance"), float) and 0 <= empty["variance"] <= 0.25):
        raise ValueError("tiles.empty must hold an occupancy in [0, 1] and a variance in [0, 0.25]")
    tiles = section.get("tiles")
    if not isinstance(tiles, list) or not 1 <= len(tiles) <= MAX_TILES:
        raise ValueError(f"tiles.tiles must be a list of 1 to {MAX_TILES} tiles")
    seen: set[str] = set()
    for tile in tiles:
        if not (isinstance(tile, dict) and isinstance(tile.get("key"), str) and _KEY.fullmatch(tile["key"])):
            raise ValueError("every tile needs a key '<i>_<j>'")
        key = tile["key"]
        if key in seen:
            raise ValueError(f"tile {key} is listed twice")
        seen.add(key)
        if not _count(tile.get("hinges"), 1) or not _count(tile.get("steps")):
            raise ValueError(f"tile {key}: hinges must be an integer >= 1 and steps >= 0")
        bounds = tile.get("hinge_bounds")
        if not (isinstance(bounds, list) and len(bounds) == 4
                and all(isinstance(v, (int, float)) and math.isfinite(v) for v in bounds)
                and bounds[0] <= bounds[2] and bounds[1] <= bounds[3]):
            raise ValueError(f"tile {key}: hinge_bounds must be four ordered finite numbers")
    total = sum(t["hinges"] for t in tiles)
    if total != meta["model"]["hinges"]:
        raise ValueError(f"model.hinges is {meta['model']['hinges']}, but the tiles hold {total}")


# -- reading --------------------------------------------------------------------------------------
def _open(path: Path) -> NpzReader:
    return NpzReader(path, max_entries=MAX_TILES * len(TILE_ARRAYS) + 16)


def read_meta(path: Path) -> Any:
    """The ``meta`` of a model file (bounded), or None when it is no readable zip with one."""
    try:
        with _open(path) as npz:
            if not npz.has("meta"):
                return None
            return npz.read_json("meta", max_chars=MAX_TILED_META_CHARS, max_depth=MAX_META_DEPTH)
    except (OSError, NpzError):
        return None


def is_tiled(path: Path) -> bool:
    if not Path(path).is_file():
        return False
    meta = read_meta(path)
    return isinstance(meta, dict) and meta.get("layout") == LAYOUT


class TiledModelFile:
    """An open tiled model: the checked ``meta`` at once, each tile's arrays when asked (``read_tile``)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._npz = _open(self.path)
        except OSError as exc:
            raise InputError.from_os_error(self.path, exc) from None
        except NpzError as exc:
            raise InputError(self.path, f"corrupt tiled model: {exc}") from None
        try:
            meta = self._npz.read_json("meta", max_chars=MAX_TILED_META_CHARS, max_depth=MAX_META_DEPTH)
            if isinstance(meta, dict) and isinstance(meta.get("schema_version"), int) \
                    and meta["schema_version"] > TILED_SCHEMA_VERSION:
                raise InputError(self.path, f"model schema {meta['schema_version']} is newer than this abhm reads "
                                            f"({TILED_SCHEMA_VERSION})")
            check_tiled_meta(meta)
        except (NpzError, ValueError) as exc:
            self._npz.close()
            raise InputError(self.path, f"corrupt tiled model: {exc}") from None
        except BaseException:
            self._npz.close()
            raise
        self.meta: dict[str, Any] = meta
        self.tiles: dict[str, dict[str, Any]] = {t["key"]: t for t in meta["tiles"]["tiles"]}

    def close(self) -> None:
        self._npz.close()

    def read_tile(self, key: str) -> dict[str, np.ndarray]:
        """The arrays of tile ``key``, bounded and checked like an untiled model's."""
        try:
            return read_arrays(self._npz, tile_view(self.meta, self.tiles[key]), self.path, prefix=f"tiles/{key}/")
        except OSError as exc:
            raise InputError.from_os_error(self.path, exc) from None
        except (NpzError, ValueError) as exc:
            raise InputError(self.path, f"corrupt tiled model: tile {key}: {exc}") from None

    def observation(self) -> ObservationRecord:
        """The map's observation record (the union of its tiles'), bounded by the runs the metadata
        declares and checked as an untiled model's."""
        declared = self.meta["observation"]
        require_memory(12 * int(declared["runs"]) * LOAD_FACTOR, f"the observation record of this model "
                       f"({declared['runs']:,} runs)", "use a machine with more memory", path=self.path,
                       error=InputError)
        try:
            runs = self._npz.read("observed_runs", dtype="int32", shape=(declared["runs"], 3))
            record = ObservationRecord(float(declared["resolution"]), runs)
            record.validate()
        except OSError as exc:
            raise InputError.from_os_error(self.path, exc) from None
        except (NpzError, ValueError) as exc:
            raise InputError(self.path, f"corrupt tiled model: {exc}") from None
        if record.cells != declared["cells"]:
            raise InputError(self.path, f"corrupt tiled model: observed_runs hold {record.cells} cells, the metadata "
                                        f"says {declared['cells']}")
        return record

    def held_out_scans(self) -> np.ndarray:
        scans = int(self.meta["holdout"]["scans"]) if "holdout" in self.meta else 0
        if not self._npz.has("held_out_scans"):
            return np.zeros(0, dtype=np.int64)
        try:
            held = self._npz.read("held_out_scans", dtype="int64", shape=(scans,))
        except NpzError as exc:
            raise InputError(self.path, f"corrupt tiled model: {exc}") from None
        if held.size and int(held.min()) < 0:
            raise InputError(self.path, "corrupt tiled model: negative held-out scan indices")
        return held
