"""Fault injection for tiled builds: a damaged or tampered DIR/tiles at every file and field on
``--resume``, Ctrl-C of a tiled build's process group, a killed Dask scheduler, every worker lost,
a port that accepts TCP but is not Dask, tls:// and ucx:// addresses, a failed fresh build, and
``--force`` beside the user's own files in DIR/tiles.

One interrupted tiled build is made once (``interrupted``) and copied for each case; the resumes
run on one embedded cluster of the module, given as ``--scheduler``, so a case costs the tiles it
trains, not a cluster's start. A damaged result is trained again and a damaged shard, held-out file
or poses file makes the ingest again, each with a warning naming the file, and the map is then
bit-identical to an uninterrupted build's; a damaged manifest is exit 3 naming it, and nothing in
the directory changes.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from abhm_cli.config_tiles import TileSettings
from abhm_cli.distributed import Engine, connect
from abhm_cli.formats.csv_scans import write_csv_scans
from abhm_cli.formats.tiled_model_npz import MAX_TILES
from abhm_cli.simulate import SimulationSettings, simulate
from tests.faults import ABHM, error_line, invoke

pytestmark = pytest.mark.slow

FLAGS = ["--tile-size", "8", "--iterations", "40", "--batch-size", "256", "--holdout", "blocks:0.1:10", "--seed", "0",
         "--threads", "1"]
LONG = ["--tile-size", "8", "--iterations", "150", "--batch-size", "256", "--holdout", "blocks:0.1:10", "--seed", "0"]
BIN = Path(sys.executable).parent


# -- a shared interrupted build -------------------------------------------------------------------
@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("faults_tiles") / "world.csv"
    write_csv_scans(path, simulate(SimulationSettings(width=14, height=9, scans=90, seed=4)).scans)
    return path


@pytest.fixture(scope="module")
def cluster() -> Iterator[Engine]:
    with connect(TileSettings(workers=2)) as engine:
        yield engine


def posterior(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files if k.startswith("tiles/") or k in ("held_out_scans", "observed_runs")}


def map_differences(path: Path, reference: dict[str, np.ndarray]) -> list[str]:
    """The entries in which the map at ``path`` differs from ``reference`` ([]: bit-identical)."""
    got = posterior(path)
    return sorted(k for k in got.keys() | reference.keys()
                  if k not in got or k not in reference or not np.array_equal(got[k], reference[k]))


def same_map(path: Path, reference: dict[str, np.ndarray]) -> bool:
    return not map_differences(path, reference)


@pytest.fixture(scope="module")
def reference(log: Path, cluster: Engine, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted build, its DIR/tiles kept (``keep_tiles``)."""
    from abhm_cli.config import resolve_settings
    from abhm_cli.tiled_build import build_tiled

    out = tmp_path_factory.mktemp("faults_tiles_ref") / "built"
    flags = {"tiles.size": "8", "train.iterations": 40, "train.batch_size": 256, "holdout.spec": "blocks:0.1:10",
             "train.seed": 0, "train.threads": 1}
    result = build_tiled([log], out, resolve_settings(None, flags), progress=False, client=cluster.client,
                         keep_tiles=True)
    assert result.tiles >= 6
    return out


@pytest.fixture(scope="module")
def reference_map(reference: Path) -> dict[str, np.ndarray]:
    return posterior(reference / "model.npz")


@pytest.fixture(scope="module")
def interrupted(reference: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference as a build interrupted with one tile (``unfinished``) still to train."""
    out = tmp_path_factory.mktemp("faults_tiles_state") / "b"
    shutil.copytree(reference, out)
    (out / "model.npz").unlink()
    (out / "poses.tum").unlink()
    manifest = out / "tiles" / "manifest.json"
    data = json.loads(manifest.read_text())
    key = unfinished_key(data)
    del data["done"][key]
    (out / "tiles" / "results" / f"{key}.npz").unlink()
    manifest.write_text(json.dumps(data, indent=1, sort_keys=True))
    return out


def unfinished_key(data: dict[str, Any]) -> str:
    return min((k for k, d in data["done"].items() if d["samples"] > 0), key=lambda k: data["done"][k]["samples"])


def state(interrupted: Path, tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    out = tmp_path / "b"
    shutil.copytree(interrupted, out)
    return out, json.loads((out / "tiles" / "manifest.json").read_text())


def resume(log: Path, out: Path, cluster: Engine, *extra: Any) -> Any:
    return invoke("build", log, "-o", out, "--resume", "--scheduler", cluster.address, *extra)


def snapshot(directory: Path) -> dict[str, bytes]:
    return {p.relative_to(directory).as_posix(): p.read_bytes() for p in sorted(directory.rglob("*"))
            if p.is_file() and p.name != ".abhm.lock"}


def warnings_of(result: Any) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("Warning: ")]


def repaired(log: Path, out: Path, cluster: Engine, reference_map: dict[str, np.ndarray]) -> list[str]:
    """Resume ``out``: it must finish with the uninterrupted build's map; its warnings."""
    result = resume(log, out, cluster)
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    assert map_differences(out / "model.npz", reference_map) == [], result.output
    assert not (out / "tiles").exists()
    return warnings_of(result)


# -- damaged bytes ----------------------------------------------------------------------------------
def garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(7).bytes(3000))


def truncate(fraction: float) -> Callable[[Path], None]:
    def cut(path: Path) -> None:
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * fraction)])
    return cut


def missing(path: Path) -> None:
    path.unlink()


def a_pickle(path: Path) -> None:
    path.write_bytes(pickle.dumps({"position_mean": np.zeros((3, 2))}))


def grown(path: Path) -> None:
    path.write_bytes(path.read_bytes() + bytes(40))


def flipped(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def nan_in_record(path: Path) -> None:
    """A NaN over the first point's x in a shard (its frame header is at byte 16)."""
    data = bytearray(path.read_bytes())
    data[32:40] = np.array([np.nan]).tobytes()
    path.write_bytes(bytes(data))


def npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as handle:
        np.lib.format.write_array(handle, array, allow_pickle=True)


class Zeros:
    """An entry of ``shape`` zeros of ``descr``, streamed into the archive (a decompression bomb:
    a few hundred kB that expand to the whole array)."""

    def __init__(self, descr: str, shape: tuple[int, ...]) -> None:
        self.descr, self.shape = descr, shape

    def write(self, handle: Any) -> None:
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": self.descr, "fortran_order": False,
                                                      "shape": self.shape})
        handle.write(header.getvalue())   # the magic string, then the header
        left = math.prod(self.shape) * np.dtype(self.descr).itemsize
        chunk = bytes(1 << 20)
        while left > 0:
            handle.write(chunk[:left])
            left -= len(chunk)


def write_npz(path: Path, entries: dict[str, Any]) -> None:
    """An archive of ``entries``: arrays (object arrays pickled, as numpy would) or Zeros."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, value in entries.items():
            if isinstance(value, Zeros):
                with archive.open(name + ".npy", "w", force_zip64=True) as handle:
                    value.write(handle)
            else:
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=True)
                archive.writestr(name + ".npy", buffer.getvalue())


def arrays_of(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


# A tile's result damaged in every way, each a function of (path, its arrays) writing the damage.
def _replace(name: str, change: Callable[[np.ndarray], Any]) -> Callable[[Path, dict[str, np.ndarray]], None]:
    def damage(path: Path, arrays: dict[str, np.ndarray]) -> None:
        write_npz(path, {**arrays, name: change(arrays[name])})
    return damage


def _drop(name: str) -> Callable[[Path, dict[str, np.ndarray]], None]:
    def damage(path: Path, arrays: dict[str, np.ndarray]) -> None:
        write_npz(path, {k: v for k, v in arrays.items() if k != name})
    return damage


def _nan(a: np.ndarray) -> np.ndarray:
    b = a.astype(a.dtype, copy=True)
    b.reshape(-1)[0] = np.nan
    return b


def _object(a: np.ndarray) -> np.ndarray:
    return np.array([None] * max(a.size, 1), dtype=object)


RESULT_ENTRIES = ["position_mean", "position_std", "prior_positions", "log_gamma_mean", "log_gamma_std", "weight_mean",
                  "weight_std", "bias", "hinge_radius", "hinge_spacing", "elbo", "observed_runs", "counts", "steps",
                  "surface_hinges", "hinge_bounds", "train_seconds", "peak_rss"]
FLOATS = {"position_mean", "position_std", "prior_positions", "log_gamma_mean", "log_gamma_std", "weight_mean",
          "weight_std", "bias", "hinge_radius", "hinge_spacing", "hinge_bounds", "train_seconds"}


def result_damages() -> list[tuple[str, Callable[[Path, dict[str, np.ndarray]], None]]]:
    cases: list[tuple[str, Callable[[Path, dict[str, np.ndarray]], None]]] = []
    for name in RESULT_ENTRIES:
        cases.append((f"{name}: missing", _drop(name)))
        cases.append((f"{name}: wrong shape", _replace(name, lambda a: np.stack([a, a]) if a.ndim == 0 else a[:-1])))
        cases.append((f"{name}: wrong dtype", _replace(name, lambda a: a.astype(np.float32 if a.dtype == np.float64
                                                                                  else np.float64))))
        cases.append((f"{name}: object array", _replace(name, _object)))
        if name in FLOATS:
            cases.append((f"{name}: NaN", _replace(name, _nan)))
    whole: dict[str, Callable[[Path], None]] = {"garbage": garbage, "truncated to 10%": truncate(0.1),
                                                "truncated to 90%": truncate(0.9), "missing": missing,
                                                "a pickle": a_pickle, "flipped byte": flipped}
    for label, damage in whole.items():
        cases.append((f"file: {label}", lambda path, arrays, damage=damage: damage(path)))
    cases.append(("counts of another tile", _replace("counts", lambda a: a + 1)))
    cases.append(("steps of another build", _replace("steps", lambda a: a + 1)))
    cases.append(("negative standard deviations", _replace("weight_std", lambda a: -np.abs(a) - 1)))
    cases.append(("hinge bounds outside the region", _replace("hinge_bounds", lambda a: a + 1000)))
    cases.append(("zip bomb in observed_runs",
                  lambda path, arrays: write_npz(path, {**{k: v for k, v in arrays.items() if k != "observed_runs"},
                                                        "observed_runs": Zeros("<i4", (1 << 21, 3))})))
    cases.append(("zip bomb of hinges",
                  lambda path, arrays: write_npz(path, {**arrays, "position_mean": Zeros("<f4", (1 << 22, 2))})))
    return cases


RESULT_CASES = result_damages()


def check(out: Path) -> tuple[Any, list[str]]:
    """What a resume of ``out`` finds in DIR/tiles (``tiled_build._check_state``, which reads every
    file the resume uses), and its warnings, without training anything."""
    from abhm_cli.config import Settings, load_yaml
    from abhm_cli.tiled_build import Manifest, _check_state

    settings = Settings.from_dict(load_yaml(out / "config.yaml"))
    warnings: list[str] = []
    found = _check_state(out / "tiles", Manifest.load(out / "tiles" / "manifest.json"), settings, warnings)
    return found, warnings


def finished_tiles(data: dict[str, Any]) -> list[str]:
    return sorted((k for k, d in data["done"].items() if d["samples"] > 0), key=lambda k: data["done"][k]["samples"])


def test_every_damaged_tile_result_is_found(interrupted: Path, tmp_path: Path) -> None:
    """Each entry of a finished tile's result missing, of another shape or dtype, an object array,
    NaN, and the whole file garbage, truncated, missing, a pickle, a flipped byte, bombs: the
    resume's check names the file and trains the tile again (and makes no ingest anew)."""
    out, data = state(interrupted, tmp_path)
    key = finished_tiles(data)[-1]
    path = out / "tiles" / "results" / f"{key}.npz"
    good = path.read_bytes()
    assert len(RESULT_CASES) > 90
    for label, damage in RESULT_CASES:
        path.write_bytes(good)
        damage(path, arrays_of(path))
        found, warnings = check(out)
        reason = "no such file" if label == "file: missing" else "corrupt tile result: "
        assert len(warnings) == 1 and warnings[0].startswith(f"{path}: {reason}"), (label, warnings)
        assert warnings[0].endswith(f"; tile {key} is trained again") and "\n" not in warnings[0], (label, warnings)
        assert key in found.todo and not found.reingest, label
    path.write_bytes(good)
    found, warnings = check(out)
    assert warnings == [] and key not in found.todo and not found.reingest


def test_damaged_tile_results_are_trained_again(log: Path, interrupted: Path, cluster: Engine,
                                                reference_map: dict[str, np.ndarray], tmp_path: Path) -> None:
    """Several finished tiles' results damaged at once, each in another way: each is named in a
    warning and trained again, and the map is the uninterrupted build's."""
    out, data = state(interrupted, tmp_path)
    chosen = dict(c for c in RESULT_CASES if c[0] in ("file: garbage", "file: truncated to 90%", "file: missing",
                                                      "file: a pickle", "weight_mean: NaN", "bias: object array",
                                                      "zip bomb in observed_runs"))
    finished = finished_tiles(data)
    assert len(finished) >= len(chosen)
    expected = []
    for key, (label, damage) in zip(finished, chosen.items()):
        path = out / "tiles" / "results" / f"{key}.npz"
        damage(path, arrays_of(path))
        expected.append((label, f"Warning: {path}: ", f"; tile {key} is trained again"))
    warnings = repaired(log, out, cluster, reference_map)
    assert len(warnings) == len(expected), warnings
    for label, start, end in expected:
        assert len([w for w in warnings if w.startswith(start) and w.endswith(end)]) == 1, (label, warnings)


def test_a_result_bomb_is_refused_before_it_is_decompressed(interrupted: Path, tmp_path: Path) -> None:
    """The reader refuses a bomb from its headers: the 192 MB of zeros are never expanded."""
    import tracemalloc

    from abhm_cli.config import Settings, load_yaml
    from abhm_cli.errors import InputError
    from abhm_cli.formats.tiled_state import Manifest, read_held_out, read_tile_result
    from abhm_cli.tiled_build import _common_meta, _expectation, _grid

    out, data = state(interrupted, tmp_path)
    key = finished_tiles(data)[0]
    path = out / "tiles" / "results" / f"{key}.npz"
    arrays = arrays_of(path)
    write_npz(path, {**{k: v for k, v in arrays.items() if k != "observed_runs"},
                     "observed_runs": Zeros("<i4", (1 << 24, 3))})
    assert path.stat().st_size < 1 << 20
    manifest = Manifest.load(out / "tiles" / "manifest.json")
    settings = Settings.from_dict(load_yaml(out / "config.yaml"))
    held = read_held_out(out / "tiles" / "held_out_scans.npy", manifest.data["held"])
    expect = _expectation(key, manifest.data, _grid(manifest.data), settings,
                          _common_meta(settings, manifest.data, [], held))
    tracemalloc.start()
    with pytest.raises(InputError, match=r"corrupt tile result: array 'observed_runs' declares 201326592 bytes"):
        read_tile_result(path, expect)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 << 20


SHARD_DAMAGES: dict[str, Callable[[Path], None]] = {
    "garbage": garbage, "truncated": truncate(0.6), "missing": missing, "grown": grown, "flipped byte": flipped,
    "NaN": nan_in_record, "empty": lambda path: path.write_bytes(b""), "a directory": lambda p: (p.unlink(), p.mkdir()),
}


def _shard_to_train(out: Path, data: dict[str, Any]) -> Path:
    return next(p for p in sorted((out / "tiles" / "shards").iterdir()) if p.stem not in data["done"])


def test_every_damaged_shard_is_found(interrupted: Path, tmp_path: Path) -> None:
    out, data = state(interrupted, tmp_path)
    shard = _shard_to_train(out, data)
    good = shard.read_bytes()
    for label, damage in SHARD_DAMAGES.items():
        if shard.is_dir():
            shard.rmdir()
        shard.write_bytes(good)
        damage(shard)
        found, warnings = check(out)
        reason = {"missing": "no such file", "a directory": "is a directory, not a file"}.get(label, "corrupt shard: ")
        assert warnings == [w for w in warnings if w.startswith(f"{shard}: {reason}")] and len(warnings) == 1, \
            (label, warnings)
        assert warnings[0].endswith("; the shards are made again from the inputs") and found.reingest, label


@pytest.mark.parametrize("label", ["missing", "flipped byte"])
def test_a_damaged_shard_is_made_again_from_the_inputs(log: Path, interrupted: Path, cluster: Engine,
                                                       reference_map: dict[str, np.ndarray], tmp_path: Path,
                                                       label: str) -> None:
    out, data = state(interrupted, tmp_path)
    shard = _shard_to_train(out, data)
    SHARD_DAMAGES[label](shard)
    warnings = repaired(log, out, cluster, reference_map)
    reason = "no such file" if label == "missing" else "corrupt shard: its CRC-32 is not the one the ingest recorded"
    assert len(warnings) == 1 and warnings[0].startswith(f"Warning: {shard}: {reason}"), warnings
    assert warnings[0].endswith("; the shards are made again from the inputs"), warnings


HELD_DAMAGES: dict[str, Callable[[Path], None]] = {
    "garbage": garbage, "truncated": truncate(0.7), "missing": missing, "a pickle": a_pickle,
    "float64": lambda p: npy(p, np.load(p).astype(np.float64)),
    "NaN": lambda p: npy(p, np.full(np.load(p).shape, np.nan)),
    "object array": lambda p: npy(p, np.load(p).astype(object)),
    "int32": lambda p: npy(p, np.load(p).astype(np.int32)),
    "big-endian": lambda p: npy(p, np.load(p).astype(">i8")),
    "one scan less": lambda p: npy(p, np.load(p)[:-1]),
    "another scan": lambda p: npy(p, np.load(p) + 1),
    "2-d": lambda p: npy(p, np.load(p)[None, :]),
    "grown": grown, "empty": lambda p: p.write_bytes(b""),
}


def test_every_damaged_held_out_file_is_found(interrupted: Path, tmp_path: Path) -> None:
    out, _ = state(interrupted, tmp_path)
    held = out / "tiles" / "held_out_scans.npy"
    good = held.read_bytes()
    for label, damage in HELD_DAMAGES.items():
        held.write_bytes(good)
        damage(held)
        found, warnings = check(out)
        reason = "no such file" if label == "missing" else "corrupt held-out scans: "
        assert len(warnings) == 1 and warnings[0].startswith(f"{held}: {reason}"), (label, warnings)
        assert warnings[0].endswith("; the ingest is made again from the inputs") and found.reingest, label


@pytest.mark.parametrize("label", ["object array", "truncated"])
def test_a_damaged_held_out_file_is_made_again_from_the_inputs(log: Path, interrupted: Path, cluster: Engine,
                                                               reference_map: dict[str, np.ndarray], tmp_path: Path,
                                                               label: str) -> None:
    out, _ = state(interrupted, tmp_path)
    held = out / "tiles" / "held_out_scans.npy"
    HELD_DAMAGES[label](held)
    warnings = repaired(log, out, cluster, reference_map)
    reason = {"object array": "corrupt held-out scans: array 'held_out_scans.npy' holds pickled (object) data, which "
                              "abhm never loads",
              "truncated": "corrupt held-out scans: the file holds"}[label]
    assert len(warnings) == 1 and warnings[0].startswith(f"Warning: {held}: {reason}"), warnings
    assert warnings[0].endswith("; the ingest is made again from the inputs")


POSES_DAMAGES: dict[str, Callable[[Path], None]] = {"garbage": garbage, "truncated": truncate(0.5), "missing": missing,
                                                    "flipped byte": flipped, "grown": grown}


def test_every_damaged_poses_file_is_found(interrupted: Path, tmp_path: Path) -> None:
    out, _ = state(interrupted, tmp_path)
    poses = out / "tiles" / "poses.tum"
    good = poses.read_bytes()
    for label, damage in POSES_DAMAGES.items():
        poses.write_bytes(good)
        damage(poses)
        found, warnings = check(out)
        reason = "no such file" if label == "missing" else "corrupt poses: "
        assert len(warnings) == 1 and warnings[0].startswith(f"{poses}: {reason}"), (label, warnings)
        assert found.reingest, label


def test_damaged_poses_are_made_again_from_the_inputs(log: Path, interrupted: Path, cluster: Engine,
                                                      reference: Path, reference_map: dict[str, np.ndarray],
                                                      tmp_path: Path) -> None:
    out, _ = state(interrupted, tmp_path)
    poses = out / "tiles" / "poses.tum"
    flipped(poses)
    warnings = repaired(log, out, cluster, reference_map)
    assert warnings == [f"Warning: {poses}: corrupt poses: its CRC-32 is not the one the ingest recorded (the file "
                        "changed); the ingest is made again from the inputs"]
    assert (out / "poses.tum").read_bytes() == (reference / "poses.tum").read_bytes()


# -- the manifest: exit 3 naming it, nothing touched ------------------------------------------------
def _leaves(data: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Every leaf of the manifest; of the per-tile mappings only the first tile's."""
    if isinstance(data, dict) and data:
        items = list(data.items())
        if path and path[-1] in ("tiles", "shards", "done"):
            items = items[:1]
        for key, value in items:
            yield from _leaves(value, (*path, key))
    elif isinstance(data, list) and data:
        yield from _leaves(data[0], (*path, 0))
    else:
        yield path, data


def _field(path: tuple[Any, ...]) -> str:
    """How the reader names the field at ``path``: list items by their list, the entries of a
    sample_stats mapping by the mapping."""
    names = [str(p) for p in path if not isinstance(p, int)]
    if names and names[0] == "sample_stats":
        names = names[:2]
    return ".".join(names)


def _set(data: Any, path: tuple[Any, ...], value: Any) -> Any:
    copy = json.loads(json.dumps(data))
    node = copy
    for p in path[:-1]:
        node = node[p]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return copy


_DELETE = object()


def manifest_cases(data: dict[str, Any]) -> list[tuple[str, str, Any]]:
    """(label, what the message names, the tampered manifest) for every field of ``data``."""
    cases = []
    for path, value in _leaves(data):
        for bad in (float("nan"), -1, "x", None, [1]):
            if bad != value and not (isinstance(value, list) and value == bad):
                cases.append((f"{path}={bad!r}", _field(path), _set(data, path, bad)))
    seen = set()
    for path, _ in _leaves(data):
        for depth in range(1, len(path) + 1):
            parent = path[:depth]
            optional = (parent[0] == "done" and depth == 2) or parent[-1] in ("train_seconds", "peak_rss")
            if parent in seen or isinstance(parent[-1], int) or optional or (parent[0] == "sample_stats" and depth > 2):
                continue
            seen.add(parent)
            cases.append((f"{parent} missing", str(parent[-1]), _set(data, parent, _DELETE)))
    cases.append(("unknown field", "an unknown field 'extra'", {**data, "extra": 1}))
    cases.append(("NaN grid size", "grid.size must be a finite number > 0, not nan",
                  _set(data, ("grid", "size"), float("nan"))))
    cases.append(("zero grid size", "grid.size must be a finite number > 0, not 0", _set(data, ("grid", "size"), 0)))
    key = next(iter(data["tiles"]))
    cases.append(("a wrong key", "tiles has a key 'zero' that names no tile ('<i>_<j>')",
                  {**data, "tiles": {"zero" if k == key else k: v for k, v in data["tiles"].items()}}))
    cases.append(("a far tile key", "tiles has a key '99999999_0' that names no tile",
                  {**data, "tiles": {"99999999_0" if k == key else k: v for k, v in data["tiles"].items()}}))
    many = {f"{i}_{j}": {"points": 1, "occupied": 0, "segments": 0, "free": 0} for i in range(230) for j in range(220)}
    cases.append(("a huge tile count", f"tiles lists {len(many)} tiles, more than the {MAX_TILES} a model holds",
                  {**data, "tiles": many}))
    cases.append(("a done tile that is no tile", "done.77_77 must be a tile of the manifest",
                  {**data, "done": {**data["done"], "77_77": next(iter(data["done"].values()))}}))
    cases.append(("a changed count", "its ingest record does not match its seal",
                  _set(data, ("tiles", key, "points"), data["tiles"][key]["points"] + 1)))
    cases.append(("another grid", "does not match its seal", _set(data, ("grid", "size"), 9.0)))
    cases.append(("another abhm's", "version 2, not 3: another abhm's", _set(data, ("version",), 2)))
    return cases


def test_every_tampered_manifest_field_is_refused_naming_it(interrupted: Path, tmp_path: Path) -> None:
    """Every field of the manifest tampered in every way, read by its one reader (the one a resume
    uses): refused with the line a resume prints, naming the field (or the seal, for a value of
    the right type that the ingest did not write)."""
    from abhm_cli.errors import InputError
    from abhm_cli.tiled_build import Manifest

    out, data = state(interrupted, tmp_path)
    manifest = out / "tiles" / "manifest.json"
    cases = manifest_cases(data)
    assert len(cases) > 250
    for label, names, tampered in cases:
        manifest.write_text(json.dumps(tampered, indent=1))
        with pytest.raises(InputError) as caught:
            Manifest.load(manifest)
        line = caught.value.line()
        assert caught.value.exit_code == 3
        assert line.startswith(f"{manifest}: corrupt tile manifest: "), (label, line)
        assert line.endswith("; start over with --force"), (label, line)
        assert names in line or "seal" in line, (label, names, line)


def test_a_tampered_manifest_is_exit_3_and_changes_nothing(log: Path, interrupted: Path, cluster: Engine,
                                                           tmp_path: Path) -> None:
    """One case of each kind through ``build --resume``: exit 3, the one line, nothing touched."""
    out, data = state(interrupted, tmp_path)
    manifest = out / "tiles" / "manifest.json"
    kinds: dict[str, tuple[str, str, Any]] = {}
    for label, names, tampered in manifest_cases(data):
        kind = label.split("'")[1] if label.startswith("(") else label   # one a top-level field, and the rest
        kinds.setdefault(kind, (label, names, tampered))
    assert len(kinds) > 20
    for label, names, tampered in kinds.values():
        manifest.write_text(json.dumps(tampered, indent=1))
        before = snapshot(out)
        result = resume(log, out, cluster)
        assert result.exit_code == 3, (label, result.output)
        line = error_line(result)
        assert line.startswith(f"Error: {manifest}: corrupt tile manifest: "), (label, line)
        assert names in line or "seal" in line, (label, names, line)
        assert snapshot(out) == before, label


@pytest.mark.parametrize("label", ["garbage", "truncated", "empty", "deep", "huge", "not UTF-8", "a directory"])
def test_a_damaged_manifest_file_is_exit_3_naming_it(log: Path, interrupted: Path, cluster: Engine, tmp_path: Path,
                                                     label: str) -> None:
    out, _ = state(interrupted, tmp_path)
    manifest = out / "tiles" / "manifest.json"
    if label == "garbage":
        manifest.write_text("{{{ not json")
    elif label == "truncated":
        manifest.write_bytes(manifest.read_bytes()[:500])
    elif label == "empty":
        manifest.write_bytes(b"")
    elif label == "deep":
        manifest.write_text("[" * 100_000 + "]" * 100_000)
    elif label == "huge":
        with open(manifest, "r+b") as handle:
            handle.truncate(1 << 27)   # sparse: 128 MB that take no room
    elif label == "not UTF-8":
        manifest.write_bytes(b"\xff\xfe{}")
    else:
        manifest.unlink()
        manifest.mkdir()
    before = snapshot(out)
    result = resume(log, out, cluster)
    assert result.exit_code == 3, result.output
    line = error_line(result)
    want = {"garbage": "corrupt tile manifest: not JSON", "truncated": "corrupt tile manifest: not JSON",
            "empty": "corrupt tile manifest: not JSON", "deep": "corrupt tile manifest: nested more than 8 levels deep",
            "huge": f"corrupt tile manifest: {1 << 27} bytes, more than abhm writes",
            "not UTF-8": "corrupt tile manifest: not UTF-8 text",
            "a directory": "is a directory, not a file"}[label]
    assert line.startswith(f"Error: {manifest}: {want}"), line
    assert snapshot(out) == before


def test_a_missing_manifest_is_refused_with_one_line(log: Path, interrupted: Path, cluster: Engine,
                                                     tmp_path: Path) -> None:
    out, _ = state(interrupted, tmp_path)
    manifest = out / "tiles" / "manifest.json"
    manifest.unlink()
    before = snapshot(out)
    result = resume(log, out, cluster)
    assert result.exit_code == 2
    assert error_line(result) == f"Error: {manifest}: missing: no tiled build to resume; start over with --force"
    assert snapshot(out) == before


def test_a_resume_with_every_tile_finished_needs_no_cluster(log: Path, reference: Path,
                                                            reference_map: dict[str, np.ndarray],
                                                            tmp_path: Path) -> None:
    """Only the assembly was left: nothing to train, so no scheduler is contacted (this one does
    not exist)."""
    out = tmp_path / "b"
    shutil.copytree(reference, out)
    (out / "model.npz").unlink()
    result = invoke("build", log, "-o", out, "--resume", "--scheduler", f"tcp://127.0.0.1:{_free_port()}")
    assert result.exit_code == 0, result.output
    assert "trained 0, reused" in result.output and same_map(out / "model.npz", reference_map)


# -- --force and failed fresh builds ------------------------------------------------------------------
def test_force_keeps_the_users_files_in_the_tiles_directory(log: Path, interrupted: Path, cluster: Engine,
                                                            reference_map: dict[str, np.ndarray],
                                                            tmp_path: Path) -> None:
    out, _ = state(interrupted, tmp_path)
    mine = {"tiles/notes.txt": b"mine", "tiles/shards/README": b"mine too", "tiles/results/plot.png": b"png",
            "tiles/results/0_0.npz.bak": b"a backup", "tiles/mine/0_0.shard": b"not abhm's"}
    for name, data in mine.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    result = invoke("build", log, "-o", out, "--force", *FLAGS, "--scheduler", cluster.address)
    assert result.exit_code == 0, result.output
    assert same_map(out / "model.npz", reference_map)
    left = {p.relative_to(out).as_posix(): p.read_bytes() for p in (out / "tiles").rglob("*") if p.is_file()}
    assert left == mine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class DaskPair:
    """A `dask scheduler` and one `dask worker` in their own process groups."""

    def __init__(self) -> None:
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.scheduler = subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                                           str(self.port), "--no-dashboard"], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, start_new_session=True)
        self.worker = self.start_worker()

    def start_worker(self) -> subprocess.Popen:
        from distributed import Client

        self.worker = subprocess.Popen([str(BIN / "dask"), "worker", self.address, "--nworkers", "1", "--nthreads",
                                        "1", "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                       start_new_session=True)
        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(1, timeout=90)
        return self.worker

    def kill(self, proc: subprocess.Popen) -> None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=30)

    def close(self) -> None:
        self.kill(self.worker)
        self.kill(self.scheduler)


@pytest.fixture(scope="module")
def dask_pair() -> Iterator[DaskPair]:
    pair = DaskPair()
    try:
        yield pair
    finally:
        pair.close()


def _wait_for(condition: Callable[[], bool], proc: subprocess.Popen, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        if condition():
            return
        time.sleep(0.02)
    raise AssertionError(f"not reached (the build exited {proc.returncode})")


def _manifest(out: Path) -> dict[str, Any]:
    return json.loads((out / "tiles" / "manifest.json").read_text())


def _finished(out: Path) -> int:
    try:
        return len(_manifest(out)["done"])
    except (OSError, ValueError, KeyError):
        return 0


@contextlib.contextmanager
def build_child(log: Path, out: Path, flags: list[str], *args: str,
                env: dict[str, str] | None = None) -> Iterator[subprocess.Popen]:
    """``abhm build`` in its own process group; killed with it if still running."""
    proc = subprocess.Popen([*ABHM, "build", str(log), "-o", str(out), *flags, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, **(env or {})})
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=60)


def test_ctrl_c_of_the_process_group_keeps_the_finished_tiles(log: Path, cluster: Engine, tmp_path: Path,
                                                              reference_map: dict[str, np.ndarray]) -> None:
    """SIGINT to the build's whole process group (what a terminal's Ctrl-C does), the embedded
    cluster's workers included: one line, exit 130, the finished tiles kept, and --resume ends with
    an uninterrupted build's map."""
    out = tmp_path / "b"
    with build_child(log, out, FLAGS, "--workers", "2") as proc:
        _wait_for(lambda: _finished(out) >= 1, proc)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    data = _manifest(out)
    done = len(data["done"])
    assert stderr.splitlines() == [f"Error: {out / 'tiles' / 'manifest.json'}: interrupted with {done} of "
                                   f"{len(data['tiles'])} tiles done; continue with --resume"], stderr
    assert 1 <= done < len(data["tiles"]) and all((out / "tiles" / "results" / f"{k}.npz").exists()
                                                  for k in data["done"])
    finished = resume(log, out, cluster)
    assert finished.exit_code == 0, finished.output
    assert f"reused {done} from the interrupted build" in finished.output
    assert map_differences(out / "model.npz", reference_map) == []


def _kept(out: Path, done: int) -> None:
    """What a build that lost its cluster keeps: its settings and the finished tiles."""
    data = _manifest(out)
    assert len(data["done"]) == done >= 1
    assert all((out / "tiles" / "results" / f"{k}.npz").exists() for k in data["done"])
    assert (out / "config.yaml").exists() and (out / "build.json").exists() and not (out / "model.npz").exists()


def test_a_killed_scheduler_keeps_the_finished_tiles(log: Path, tmp_path: Path) -> None:
    pair = DaskPair()
    out = tmp_path / "b"
    try:
        with build_child(log, out, LONG, "--scheduler", pair.address) as proc:
            _wait_for(lambda: _finished(out) >= 1, proc)
            pair.kill(pair.scheduler)
            _, stderr = proc.communicate(timeout=120)
    finally:
        pair.close()
    assert proc.returncode == 1, stderr
    done = _finished(out)
    assert len(stderr.splitlines()) == 1, stderr
    line = stderr.splitlines()[0]
    assert line.startswith(f"Error: {pair.address}: lost the Dask scheduler during tile "), line
    assert line.endswith(f"; the {done} finished tiles are kept: continue with --resume"), line
    _kept(out, done)


TIMEOUT = {"ABHM_TILES_CONNECT_TIMEOUT": "3"}


def test_losing_every_worker_is_an_error_not_a_hang(log: Path, tmp_path: Path, dask_pair: DaskPair) -> None:
    out = tmp_path / "b"
    with build_child(log, out, LONG, "--scheduler", dask_pair.address, env=TIMEOUT) as proc:
        _wait_for(lambda: _finished(out) >= 1, proc)
        dask_pair.kill(dask_pair.worker)
        _, stderr = proc.communicate(timeout=90)   # without a watch on the workers: forever
    dask_pair.start_worker()
    assert proc.returncode == 1, stderr
    done = _finished(out)
    assert len(stderr.splitlines()) == 1, stderr
    line = stderr.splitlines()[0]
    assert line.startswith(f"Error: {dask_pair.address}: every Dask worker left the cluster during tile "), line
    assert line.endswith(f", and none joined within 3 s; the {done} finished tiles are kept: continue with --resume")
    _kept(out, done)


def test_a_fresh_build_that_fails_leaves_the_directory_as_it_found_it(log: Path, tmp_path: Path,
                                                                      dask_pair: DaskPair) -> None:
    """Every worker gone before the first tile finished (the largest tile trains for seconds):
    nothing to resume, so nothing is kept and the message does not say --resume (the same
    command then starts afresh)."""
    out = tmp_path / "b"
    with build_child(log, out, LONG, "--scheduler", dask_pair.address, env=TIMEOUT) as proc:
        _wait_for(lambda: (out / "tiles" / "manifest.json").exists(), proc)
        dask_pair.kill(dask_pair.worker)
        _, stderr = proc.communicate(timeout=90)
    dask_pair.start_worker()
    assert proc.returncode == 1, stderr
    tile = stderr.split("during tile ")[-1].split(",")[0]
    assert stderr.splitlines() == [f"Error: {dask_pair.address}: every Dask worker left the cluster during tile "
                                   f"{tile}, and none joined within 3 s"], stderr
    assert not out.exists()


def test_a_port_that_is_not_dask_is_an_error_within_the_timeout(log: Path, tmp_path: Path) -> None:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                held.append(server.accept()[0])   # accepts, and never says a word
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
    try:
        proc = subprocess.run([*ABHM, "build", str(log), "-o", str(tmp_path / "b"), "--tile-size", "8",
                               "--scheduler", address], capture_output=True, text=True, timeout=90,
                              env={**os.environ, "ABHM_TILES_CONNECT_TIMEOUT": "2"})
    finally:
        server.close()
        for s in held:
            s.close()
    assert proc.returncode == 1, proc.stderr
    assert error_line(proc) == (f"Error: {address}: accepts connections but did not answer as a Dask scheduler "
                                "within 2 s: is it one?")
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("address, message", [
    ("tls://127.0.0.1:8786", "a tls:// scheduler needs Dask's TLS certificates, which are not configured: set "
                             "distributed.comm.tls.ca-file, distributed.comm.tls.client.cert and "
                             "distributed.comm.tls.client.key in the Dask configuration (or the "
                             "DASK_DISTRIBUTED__COMM__TLS__... variables), or use a tcp:// address"),
    ("ucx://127.0.0.1:8786", "a ucx:// scheduler needs Dask's UCX support (the distributed-ucxx package), which is "
                             "not installed; use a tcp:// address"),
])
def test_tls_and_ucx_addresses_are_usage_errors(log: Path, tmp_path: Path, address: str, message: str) -> None:
    result = invoke("build", log, "-o", tmp_path / "b", "--tile-size", "8", "--scheduler", address)
    assert result.exit_code == 2, result.output
    assert error_line(result) == f"Error: {address}: {message}"
    assert not (tmp_path / "b").exists()


def test_too_few_open_files_is_an_error_line(log: Path, tmp_path: Path) -> None:
    """`ulimit -n 16`: the embedded cluster would fail half-started; the build says why at once."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (16, 16))

    proc = subprocess.run([*ABHM, "build", str(log), "-o", str(tmp_path / "b"), "--tile-size", "8", "--workers", "2"],
                          capture_output=True, text=True, timeout=120, preexec_fn=limit)
    assert proc.returncode == 1, proc.stderr
    assert error_line(proc) == ("Error: the open-file limit (ulimit -n) is 16, too low for an embedded Dask cluster of "
                                "2 workers (it needs about 56): raise it (ulimit -n 1024), or use fewer --workers")
    assert not (tmp_path / "b").exists()
