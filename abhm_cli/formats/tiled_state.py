"""The state of an unfinished tiled build, ``DIR/tiles/`` (spec: formats/tiled-state.md).

A tiled build's checkpoint is a directory of files abhm wrote, and ``--resume`` trusts none of
them: each has one reader here, as strict and as bounded as the model file's (``npz_reader``):
sizes are checked before anything is read, nothing is unpickled, every field and array is
checked, and the ingest's files must carry the size and CRC-32 the manifest recorded.

- ``manifest.json``: ``Manifest.load`` (``check_manifest``: every field by name, then its seal, a
  SHA-256 of the ingest's record, so a changed grid or count is not taken for the build's);
- ``held_out_scans.npy``: ``read_held_out`` (int64, the length and CRC the manifest records);
- ``poses.tum``: ``check_poses`` / ``copy_poses`` (the size and CRC the manifest records);
- ``shards/<key>.shard``: the format and its reader are ``shards.py``'s; the manifest records
  each shard's size, CRC and counts (``shard_record``), which ``shards.read_shard`` checks;
- ``results/<key>.npz``: ``write_tile_result`` / ``read_tile_result``, a tile's posterior checked
  as a tiled model's tile (``model_npz.read_arrays``) plus its counts, steps and observation record.

Every reader raises ``InputError`` naming the file. ``remove_state`` deletes abhm's own files in
the directory and nothing else.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import zlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import IO, Any

import numpy as np

from abhm_cli.atomic import atomic_open, atomic_path, is_temporary
from abhm_cli.errors import InputError
from abhm_cli.formats.model_npz import read_arrays
from abhm_cli.formats.npz_reader import NpzError, NpzReader, json_depth, read_npy
from abhm_cli.formats.tiled_model_npz import MAX_TILES, TILE_ARRAYS, tile_view
from abhm_cli.observation import ObservationRecord
from abhm_cli.samples import SampleStats
from abhm_cli.shards import ShardRecord, TileCounts

MANIFEST = "manifest.json"
HELD_FILE = "held_out_scans.npy"
TILE_POSES = "poses.tum"
SHARDS = "shards"
RESULTS = "results"
MANIFEST_VERSION = 3
MAX_MANIFEST_BYTES = 1 << 26       # about 1 kB a tile at the most tiles a model holds
MAX_MANIFEST_DEPTH = 8
MAX_INPUTS = 10_000
MAX_TILE_INDEX = (1 << 24) - 1      # shards.py packs tile indices within +-2^24
_KEY = re.compile(r"-?\d{1,8}_-?\d{1,8}")
_HEX64 = re.compile(r"[0-9a-f]{64}")
# The entries of a tile's result besides the posterior (TILE_ARRAYS) and its observation record.
RESULT_SCALARS = {"counts": ("int64", (2,)), "steps": ("int64", ()), "surface_hinges": ("int64", ()),
                  "hinge_bounds": ("float64", (4,)), "train_seconds": ("float64", ()), "peak_rss": ("int64", ())}
RESULT_ENTRIES = 32
COPY_CHUNK = 1 << 20


def _brief(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _corrupt(path: Path, what: str, problem: str) -> InputError:
    return InputError(path, f"corrupt {what}: {problem}; start over with --force")


# -- the manifest ---------------------------------------------------------------------------------
def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _integer(value: Any, low: int = 0, high: int | None = None) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value <= high)


def _need(ok: bool, name: str, rule: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"{name} must be {rule}, not {_brief(value)}")


def _mapping(data: Any, name: str, keys: set[str], optional: frozenset[str] = frozenset()) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ValueError(f"{name} must be a mapping, not {_brief(data)}")
    missing = sorted(keys - set(data))
    if missing:
        raise ValueError(f"{name} lacks {', '.join(missing)}")
    unknown = sorted(set(data) - keys - optional)
    if unknown:
        raise ValueError(f"{name} holds an unknown field {unknown[0]!r}")
    return data


def _tile_keys(data: Any, name: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ValueError(f"{name} must be a mapping, not {_brief(data)}")
    if len(data) > MAX_TILES:
        raise ValueError(f"{name} lists {len(data)} tiles, more than the {MAX_TILES} a model holds")
    for key in data:
        if not (_KEY.fullmatch(key) and all(abs(int(v)) <= MAX_TILE_INDEX for v in key.split("_"))):
            raise ValueError(f"{name} has a key {_brief(key)} that names no tile ('<i>_<j>')")
    return data


def _record(data: Any, name: str) -> None:
    _mapping(data, name, {"bytes", "crc32"})
    _need(_integer(data["bytes"]), f"{name}.bytes", "an integer >= 0", data["bytes"])
    _need(_integer(data["crc32"], 0, 2**32 - 1), f"{name}.crc32", "an integer in [0, 2^32)", data["crc32"])


def _check_sample_stats(data: Any) -> None:
    names = {f.name for f in fields(SampleStats)}
    _mapping(data, "sample_stats", names)
    defaults = SampleStats()
    for name in sorted(names):
        value, kind = data[name], type(getattr(defaults, name))
        where = f"sample_stats.{name}"
        if kind is int:
            _need(_integer(value), where, "an integer >= 0", value)
        elif kind is str:
            _need(isinstance(value, str), where, "a string", value)
        elif kind is list:
            _need(isinstance(value, list) and all(isinstance(v, str) for v in value), where, "a list of strings", value)
        else:
            _need(isinstance(value, dict) and all(_integer(v) for v in value.values()), where,
                  "a mapping of counts", value)


MANIFEST_KEYS = {"version", "inputs", "ingest", "grid", "auto", "data_bounds", "ingest_seconds", "sample_stats",
                 "poses", "poses_file", "held", "occupied_fraction", "tiles", "shards", "done", "seal"}


def check_manifest(data: Any) -> None:
    """Raise ValueError naming the first field of a manifest that is missing or malformed."""
    if not isinstance(data, dict):
        raise ValueError(f"not a JSON object but {_brief(data)}")
    if data.get("version") != MANIFEST_VERSION:
        raise ValueError(f"version {_brief(data.get('version'))}, not {MANIFEST_VERSION}: another abhm's")
    _mapping(data, "the manifest", MANIFEST_KEYS)
    inputs = data["inputs"]
    _need(isinstance(inputs, list) and 1 <= len(inputs) <= MAX_INPUTS
          and all(isinstance(i, str) and _HEX64.fullmatch(i) for i in inputs), "inputs", "a list of SHA-256 digests",
          inputs)
    for name in ("ingest", "seal"):
        _need(isinstance(data[name], str) and _HEX64.fullmatch(data[name]) is not None, name, "a SHA-256 digest",
              data[name])
    grid = _mapping(data["grid"], "grid", {"size", "margin", "blend", "origin"})
    for name in ("size", "margin"):
        _need(_number(grid[name]) and grid[name] > 0, f"grid.{name}", "a finite number > 0", grid[name])
    _need(grid["size"] >= grid["margin"], "grid.size", f"at least grid.margin ({grid['margin']!r})", grid["size"])
    _need(grid["blend"] == grid["margin"] / 2, "grid.blend", "half of grid.margin", grid["blend"])
    origin = grid["origin"]
    _need(isinstance(origin, list) and len(origin) == 2 and all(_number(v) for v in origin), "grid.origin",
          "two finite numbers", origin)
    _need(isinstance(data["auto"], str), "auto", "a string", data["auto"])
    bounds = data["data_bounds"]
    _need(isinstance(bounds, list) and len(bounds) == 4 and all(_number(v) for v in bounds)
          and bounds[0] <= bounds[2] and bounds[1] <= bounds[3], "data_bounds", "four ordered finite numbers", bounds)
    _need(_number(data["ingest_seconds"]) and data["ingest_seconds"] >= 0, "ingest_seconds", "a finite number >= 0",
          data["ingest_seconds"])
    _check_sample_stats(data["sample_stats"])
    _need(_integer(data["poses"]), "poses", "an integer >= 0", data["poses"])
    _record(data["poses_file"], "poses_file")
    held = _mapping(data["held"], "held", {"scans", "crc32"})
    _need(_integer(held["scans"]), "held.scans", "an integer >= 0", held["scans"])
    _need(_integer(held["crc32"], 0, 2**32 - 1), "held.crc32", "an integer in [0, 2^32)", held["crc32"])
    fraction = data["occupied_fraction"]
    _need(_number(fraction) and 0 <= fraction <= 1, "occupied_fraction", "a number in [0, 1]", fraction)
    tiles = _tile_keys(data["tiles"], "tiles")
    _need(len(tiles) >= 1, "tiles", "at least one tile", tiles)
    for key, counts in tiles.items():
        _mapping(counts, f"tiles.{key}", {"points", "occupied", "segments", "free"})
        for name, value in counts.items():
            _need(_integer(value), f"tiles.{key}.{name}", "an integer >= 0", value)
        _need(counts["occupied"] <= counts["points"], f"tiles.{key}.occupied", "at most its points", counts["occupied"])
    shards = _tile_keys(data["shards"], "shards")
    _need(set(shards) == set(tiles), "shards", "one record for each tile", sorted(set(shards) ^ set(tiles))[:3])
    for key, record in shards.items():
        _record(record, f"shards.{key}")
    done = _tile_keys(data["done"], "done")
    for key, entry in done.items():
        where = f"done.{key}"
        _need(key in tiles, where, "a tile of the manifest", key)
        _mapping(entry, where, {"fingerprint", "samples", "occupied", "result"},
                 frozenset({"train_seconds", "peak_rss"}))
        _record(entry["result"], f"{where}.result")
        _need(isinstance(entry["fingerprint"], str) and _HEX64.fullmatch(entry["fingerprint"]) is not None,
              f"{where}.fingerprint", "a SHA-256 digest", entry["fingerprint"])
        most = tiles[key]["points"] + tiles[key]["free"]
        _need(_integer(entry["samples"], 0, most), f"{where}.samples", f"an integer in [0, {most}]", entry["samples"])
        _need(_integer(entry["occupied"], 0, entry["samples"]), f"{where}.occupied",
              f"an integer in [0, {entry['samples']}]", entry["occupied"])
        for name in ("train_seconds", "peak_rss"):
            if name in entry:
                _need(_number(entry[name]) and entry[name] >= 0, f"{where}.{name}", "a finite number >= 0",
                      entry[name])
    if data["seal"] != seal(data):
        raise ValueError("its ingest record does not match its seal (the file was changed)")


def seal(data: dict[str, Any]) -> str:
    """SHA-256 of everything the ingest recorded (all but the finished tiles and the seal)."""
    record = {k: v for k, v in data.items() if k not in ("done", "seal")}
    return hashlib.sha256(json.dumps(record, sort_keys=True, allow_nan=False).encode()).hexdigest()


class Manifest:
    """``DIR/tiles/manifest.json``: what the ingest made (grid, counts, the records of its files)
    and the finished tiles."""

    def __init__(self, path: Path, data: dict[str, Any]) -> None:
        self.path = path
        self.data = data

    @classmethod
    def load(cls, path: Path) -> "Manifest":
        try:
            size = path.stat().st_size
            if size > MAX_MANIFEST_BYTES:
                raise _corrupt(path, "tile manifest", f"{size} bytes, more than abhm writes")
            text = path.read_bytes().decode("utf-8")
        except OSError as exc:
            raise InputError.from_os_error(path, exc) from None
        except UnicodeDecodeError:
            raise _corrupt(path, "tile manifest", "not UTF-8 text") from None
        if json_depth(text) > MAX_MANIFEST_DEPTH:
            raise _corrupt(path, "tile manifest", f"nested more than {MAX_MANIFEST_DEPTH} levels deep")
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise _corrupt(path, "tile manifest", f"not JSON ({exc})") from None
        try:
            check_manifest(data)
        except ValueError as exc:
            raise _corrupt(path, "tile manifest", str(exc)) from None
        return cls(path, data)

    def seal(self) -> None:
        """Record the seal of the ingest's record (once, when the ingest is complete)."""
        self.data["seal"] = seal(self.data)
        check_manifest(self.data)   # never write a manifest the reader refuses

    def save(self) -> None:
        with atomic_open(self.path) as handle:
            json.dump(self.data, handle, indent=1, sort_keys=True, allow_nan=False)

    @property
    def keys(self) -> list[str]:
        """The tiles, row by row."""
        return sorted(self.data["tiles"], key=lambda k: tuple(int(v) for v in k.split("_"))[::-1])

    def shard_record(self, key: str) -> ShardRecord:
        record = self.data["shards"][key]
        return ShardRecord(record["bytes"], record["crc32"], TileCounts(**self.data["tiles"][key]))

    def ingest_record(self) -> str:
        """What the ingest made, without its timing: equal for two ingests of the same inputs."""
        record = {k: v for k, v in self.data.items() if k not in ("done", "seal", "ingest_seconds")}
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def file_record(path: Path) -> dict[str, int]:
    """Size and CRC-32 of a file, read in chunks."""
    crc, size = 0, 0
    with open(path, "rb") as handle:
        while chunk := handle.read(COPY_CHUNK):
            crc, size = zlib.crc32(chunk, crc), size + len(chunk)
    return {"bytes": size, "crc32": crc}


# -- the held-out scans and the poses ---------------------------------------------------------------
def write_held_out(path: Path, held: np.ndarray) -> dict[str, int]:
    held = np.ascontiguousarray(held, dtype="<i8")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.save(handle, held, allow_pickle=False)
    return {"scans": int(held.shape[0]), "crc32": zlib.crc32(held.tobytes())}


def read_held_out(path: Path, record: dict[str, int]) -> np.ndarray:
    """The held-out scan indices: int64, the count and CRC-32 of the manifest, sorted and >= 0."""
    try:
        held = read_npy(path, dtype="<i8", shape=(record["scans"],))
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    except NpzError as exc:
        raise InputError(path, f"corrupt held-out scans: {exc}") from None
    if zlib.crc32(np.ascontiguousarray(held).tobytes()) != record["crc32"]:
        raise InputError(path, "corrupt held-out scans: their CRC-32 is not the one the ingest recorded")
    if held.size and (int(held[0]) < 0 or not np.all(np.diff(held) > 0)):
        raise InputError(path, "corrupt held-out scans: not increasing indices >= 0")
    return held


def _stream(path: Path, record: dict[str, int], out: IO[bytes] | None, what: str) -> None:
    try:
        size = path.stat().st_size
        if size != record["bytes"]:
            raise InputError(path, f"corrupt {what}: {size} bytes, but the ingest wrote {record['bytes']}")
        crc = 0
        with open(path, "rb") as handle:
            while chunk := handle.read(COPY_CHUNK):
                crc = zlib.crc32(chunk, crc)
                if out is not None:
                    out.write(chunk)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    if crc != record["crc32"]:
        raise InputError(path, f"corrupt {what}: its CRC-32 is not the one the ingest recorded (the file changed)")


def check_poses(path: Path, record: dict[str, int]) -> None:
    _stream(path, record, None, "poses")


def copy_poses(path: Path, out: IO[bytes], record: dict[str, int]) -> None:
    """Copy the poses the ingest wrote into ``out``, checking them as they go (the caller's atomic
    output is abandoned when they are not what the ingest wrote)."""
    _stream(path, record, out, "poses")


# -- the tiles' results -----------------------------------------------------------------------------
def write_tile_result(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **arrays)  # type: ignore[arg-type]  # numpy types **kwds as allow_pickle


@dataclass(frozen=True)
class ResultExpectation:
    """What a tile's result must be, from the manifest and the build's settings."""

    base: dict[str, Any]     # the map's metadata that every tile shares (``tile_view``'s first argument)
    samples: int             # training samples (the manifest's ``done`` entry)
    occupied: int
    steps: int               # the steps the trainer takes for these samples
    region: tuple[float, float, float, float]
    max_hinges: int          # no placement puts more hinges in the region
    resolution: float        # of the observation record
    history_every: int       # the trainer records the ELBO every this many steps, and at the last
    record: dict[str, int]   # the file's size and CRC-32 when the tile finished (the manifest's)


def read_tile_result(path: Path, expect: ResultExpectation) -> dict[str, np.ndarray]:
    """A tile's result, every entry's header checked before anything is decompressed and its
    values after (as a tiled model's tile, ``model_npz.read_arrays``); InputError naming the file."""
    try:
        with NpzReader(path, max_entries=RESULT_ENTRIES) as npz:
            arrays = _read_result(npz, path, expect)
        if file_record(path) != expect.record:
            raise ValueError("its CRC-32 is not the one recorded when the tile finished (the file changed)")
        return arrays
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    except (NpzError, ValueError) as exc:
        raise InputError(path, f"corrupt tile result: {exc}") from None


def _read_result(npz: NpzReader, path: Path, expect: ResultExpectation) -> dict[str, np.ndarray]:
    def scalar(name: str) -> np.ndarray:
        dtype, shape = RESULT_SCALARS[name]
        return npz.read(name, dtype=dtype, shape=shape)

    counts = scalar("counts")
    if counts.tolist() != [expect.samples, expect.occupied]:
        raise ValueError(f"counts {counts.tolist()}, but the manifest records {[expect.samples, expect.occupied]}")
    if expect.samples == 0:
        return {"counts": counts}
    absent = [name for name in (*TILE_ARRAYS, "observed_runs", *RESULT_SCALARS) if not npz.has(name)]
    if absent:
        raise ValueError(f"no array {absent[0]!r}")
    out = {name: scalar(name) for name in RESULT_SCALARS}
    steps, surface, seconds, rss = (out[k][()] for k in ("steps", "surface_hinges", "train_seconds", "peak_rss"))
    if int(steps) != expect.steps:
        raise ValueError(f"steps {int(steps)}, but the tile trains {expect.steps}")
    if not (math.isfinite(float(seconds)) and seconds >= 0 and rss >= 0):
        raise ValueError("train_seconds and peak_rss must be finite and >= 0")
    bounds = [float(v) for v in out["hinge_bounds"]]
    x0, y0, x1, y1 = expect.region
    if not (all(math.isfinite(v) for v in bounds) and x0 <= bounds[0] <= bounds[2] <= x1
            and y0 <= bounds[1] <= bounds[3] <= y1):
        raise ValueError(f"hinge_bounds {bounds} do not lie in the tile's region {list(expect.region)}")
    hinges = npz.header("position_mean").shape[0] if npz.header("position_mean").shape else 0
    if not 1 <= hinges <= expect.max_hinges:
        raise ValueError(f"{hinges} hinges, but a tile holds 1 to {expect.max_hinges}")
    if not 0 <= int(surface) <= hinges:
        raise ValueError(f"surface_hinges {int(surface)} of {hinges} hinges")
    view = tile_view(expect.base, {"hinge_bounds": bounds, "hinges": hinges, "steps": int(steps)})
    arrays = read_arrays(npz, view, path)
    arrays.pop("held_out_scans", None)
    every = expect.history_every
    recorded = [*range(every, int(steps) + 1, every), *([int(steps)] if int(steps) % every else [])]
    elbo = arrays["elbo"]
    if elbo.shape[0] != len(recorded) or not np.array_equal(elbo[:, 0], recorded) or not np.all(np.isfinite(elbo)):
        raise ValueError(f"elbo holds {elbo.shape[0]} rows, not the finite history of steps {every}, {2 * every}, ... "
                         f"{int(steps)}")
    cells = int((max(x1 - x0, y1 - y0)) / expect.resolution) + 3
    runs = npz.read("observed_runs", dtype="int32", shape=(None, 3), max_bytes=12 * cells * (cells // 2 + 1))
    record = ObservationRecord(expect.resolution, runs)
    record.validate()
    if runs.size and not (math.floor(y0 / expect.resolution) - 1 <= runs[:, 0].min()
                          and runs[:, 0].max() <= math.floor(y1 / expect.resolution) + 1
                          and math.floor(x0 / expect.resolution) - 1 <= runs[:, 1].min()
                          and runs[:, 2].max() <= math.floor(x1 / expect.resolution) + 2):
        raise ValueError("observed_runs reach beyond the tile's region")
    return {**arrays, **out, "observed_runs": runs}


# -- abhm's own files -------------------------------------------------------------------------------
def _own(kind: str, name: str) -> bool:
    """Whether ``name`` is a file a tiled build writes in a directory of ``kind``: ``""`` (DIR/tiles),
    ``"shards"`` or ``"results"``; a killed writer's temporary of one (``.NAME.XXXXXXXX.tmp``) too."""
    if is_temporary(name):
        name = name[1:].rsplit(".", 2)[0]
    if kind == "":
        return name in (MANIFEST, HELD_FILE, TILE_POSES)
    suffix = ".shard" if kind == SHARDS else ".npz"
    return name.endswith(suffix) and _KEY.fullmatch(name[: -len(suffix)]) is not None


def remove_files(directory: Path, kind: str) -> None:
    """Delete abhm's own files of ``kind`` (see ``_own``) in ``directory``, nothing else."""
    try:
        names = os.listdir(directory)
    except (FileNotFoundError, NotADirectoryError):
        return
    for name in names:
        path = directory / name
        if _own(kind, name) and not path.is_dir():
            path.unlink(missing_ok=True)


def remove_state(tiles_dir: Path) -> None:
    """Delete the files a tiled build writes in ``tiles_dir``, then the directories left empty;
    the user's files (and the directories holding them) stay."""
    remove_files(tiles_dir / SHARDS, SHARDS)
    remove_files(tiles_dir / RESULTS, RESULTS)
    remove_files(tiles_dir, "")
    for directory in (tiles_dir / SHARDS, tiles_dir / RESULTS, tiles_dir):
        try:
            directory.rmdir()
        except OSError:
            pass   # not empty (the user's files stay) or not there
