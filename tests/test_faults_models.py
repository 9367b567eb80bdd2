"""Fault injection: tampered, truncated and crafted model files and checkpoints.

A bad model is exit 3, ``Error: <file>: corrupt model: <what>`` (or another one-line InputError),
and predict writes nothing. A checkpoint is never unpickled: a crafted pickle whose loading would
create a marker file is refused with exit 3 and the marker never appears."""

from __future__ import annotations

import copy
import io
import json
import math
import os
import pickle
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from abhm_cli.errors import InputError
from abhm_cli.formats.checkpoint import load_checkpoint, save_checkpoint
from abhm_cli.formats.model_npz import load_model
from tests.conftest import FAULT_FAST
from tests.faults import error_line, invoke, listing

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.asarray(array), allow_pickle=True)
    return buffer.getvalue()


def entries_of(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def write_entries(path: Path, entries: dict[str, bytes], compression: int = zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
    return path


def arrays_and_meta(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    return arrays, json.loads(str(arrays.pop("meta")))


def tampered(src: Path, dst: Path, *, meta: Any = None, arrays: dict[str, Any] | None = None,
             meta_text: str | None = None, extra: dict[str, bytes] | None = None) -> Path:
    """``src`` with the metadata replaced and some arrays replaced (None: removed), as raw entries,
    so dtypes, shapes and even object arrays can be anything."""
    entries = entries_of(src)
    if meta is not None or meta_text is not None:
        entries["meta.npy"] = npy_bytes(np.array(meta_text if meta_text is not None else json.dumps(meta)))
    for name, value in (arrays or {}).items():
        if value is None:
            entries.pop(f"{name}.npy", None)
        else:
            entries[f"{name}.npy"] = npy_bytes(value)
    entries.update(extra or {})
    return write_entries(dst, entries)


def assert_refused(model: Path, tmp_path: Path, fragment: str = "") -> str:
    out = tmp_path / "pred"
    result = invoke("predict", model, "-o", out / "map", "--resolution", "0.5")
    assert result.exit_code == 3, result.output
    line = error_line(result)
    assert line.startswith(f"Error: {model}: "), line
    assert fragment in line, line
    assert not out.exists()
    return line


def test_the_suite_model_loads(fault_model: Path) -> None:
    arrays, meta = load_model(fault_model)
    assert meta.model.hinges == arrays["position_mean"].shape[0] > 0


def test_a_missing_model_or_a_directory_is_named(tmp_path: Path) -> None:
    for path, message in ((tmp_path / "absent.npz", "no such file"),
                          (tmp_path, "is a directory, expected a model.npz file")):
        with pytest.raises(InputError) as info:
            load_model(path)
        assert (info.value.path, info.value.message) == (str(path), message)


# -- metadata -----------------------------------------------------------------------------------
META_CASES: list[tuple[str, Any]] = [
    ("schema_version", "1"), ("schema_version", None), ("schema_version", [1]), ("schema_version", math.nan),
    ("schema_version", 0), ("schema_version", -1), ("schema_version", 1.0), ("schema_version", True),
    ("radius", 0), ("radius", math.nan), ("radius", -2.0), ("radius", math.inf), ("radius", "2"),
    ("bounds", [10, 10, 0, 0]), ("bounds", [0, 0, math.nan, 1]), ("bounds", [0, 0, 1]), ("bounds", "0,0,1,1"),
    ("data_bounds", [5, 5, 0, 0]), ("seed", -1), ("seed", "0"), ("inputs", "w.log"), ("inputs", [{"name": 1}]),
    ("priors", {"weight_var": -1}), ("settings", []), ("model", None), ("training", []),
    ("frame_id", ""), ("frame_id", 3), ("frame_id", None), ("observation", None), ("observation", []),
]


@pytest.mark.parametrize("key,value", META_CASES)
def test_tampered_metadata_is_a_corrupt_model(fault_model: Path, tmp_path: Path, key: str, value: Any) -> None:
    _, meta = arrays_and_meta(fault_model)
    meta[key] = value
    line = assert_refused(tampered(fault_model, tmp_path / "t.npz", meta=meta), tmp_path)
    assert "corrupt model: " in line or "schema" in line, line


@pytest.mark.parametrize("path,value", [
    (("model", "hinges"), 0), (("model", "hinges"), "56"), (("model", "hinges"), 10**12),
    (("model", "kernels_per_hinge"), 2), (("model", "aggregated"), "no"), (("priors", "weight_var"), math.nan),
    (("priors", "position_var"), 0.0), (("priors", "lengthscale"), -0.7), (("holdout", "scans"), 3),
    (("settings", "train"), {"learning_rate": "fast"}), (("training", "steps"), -5), (("training", "seconds"), math.nan),
    (("observation", "resolution"), 0), (("observation", "resolution"), "0.05"), (("observation", "runs"), -1),
    (("observation", "runs"), 10**12), (("observation", "cells"), 7), (("settings", "map"), {"free_thresh": 0.96}),
])
def test_tampered_nested_metadata_is_a_corrupt_model(fault_model: Path, tmp_path: Path, path: tuple[str, str],
                                                     value: Any) -> None:
    _, meta = arrays_and_meta(fault_model)
    meta[path[0]][path[1]] = value
    assert_refused(tampered(fault_model, tmp_path / "t.npz", meta=meta), tmp_path, "corrupt model: ")


def test_newer_schema_is_refused_by_name(fault_model: Path, tmp_path: Path) -> None:
    _, meta = arrays_and_meta(fault_model)
    meta["schema_version"] = 99
    assert_refused(tampered(fault_model, tmp_path / "t.npz", meta=meta), tmp_path, "newer than this abhm reads")


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                           max_leaves=20)


@SETTINGS
@given(json_values)
def test_any_json_as_metadata_is_refused_in_one_line(fault_model: Path, tmp_path: Path, value: Any) -> None:
    with pytest.raises(InputError, match="corrupt model|not an abhm model"):
        load_model(tampered(fault_model, tmp_path / "t.npz", meta_text=json.dumps(value)))


@pytest.mark.parametrize("text", ["[" * 5000 + "]" * 5000, "{" * 40 + "}" * 40, "not json", ""])
def test_deep_or_malformed_json_is_a_corrupt_model(fault_model: Path, tmp_path: Path, text: str) -> None:
    assert_refused(tampered(fault_model, tmp_path / "t.npz", meta_text=text), tmp_path, "corrupt model: ")


def test_huge_metadata_is_refused_before_it_is_read(fault_model: Path, tmp_path: Path) -> None:
    assert_refused(tampered(fault_model, tmp_path / "t.npz", meta_text=" " * (2 << 20)), tmp_path, "characters long")


# -- arrays -------------------------------------------------------------------------------------
def _arrays(fault_model: Path) -> dict[str, np.ndarray]:
    return arrays_and_meta(fault_model)[0]


ARRAY_CASES: list[tuple[str, Any, str]] = [
    ("bias", np.zeros(0, np.float32), "shape"),
    ("bias", np.float32(0.5), "shape"),
    ("bias", np.zeros(3, np.float32), "shape"),
    ("bias", np.array(["a", "b"]), "<U1"),
    ("bias", np.array([0.0, -1.0], np.float32), "negative"),
    ("weight_mean", "int32", "int32"),
    ("weight_mean", "bool", "bool"),
    ("weight_mean", "complex64", "complex64"),
    ("weight_mean", "float64", "float64"),
    ("weight_mean", ">f4", ">f4"),
    ("weight_std", "negate", "negative"),
    ("position_std", "negate", "negative"),
    ("weight_mean", "nan", "non-finite"),
    ("position_mean", "huge", "beyond"),
    ("position_mean", "drift", "hinges moved"),
    ("log_gamma_mean", "collapse", "log_gamma_mean"),
    ("position_mean", "extra_row", "shape"),
    ("log_gamma_mean", "flat", "shape"),
    ("held_out_scans", np.array([1.5]), "float64"),
    ("held_out_scans", np.array([-1, 2, 3, 4, 5], np.int64), "negative"),
    ("elbo", np.zeros((5, 3)), "shape"),
    ("position_mean", None, "missing arrays"),
    ("weight_mean", np.array([object()], dtype=object), "object"),
    ("observed_runs", None, "missing arrays"),
    ("observed_runs", "int64", "int64"),
    ("observed_runs", "reverse", "not sorted"),
    ("observed_runs", "empty_run", "empty or reversed run"),
    ("observed_runs", "far", "beyond"),
    ("observed_runs", "ravel", "shape"),
]


@pytest.mark.parametrize("name,change,fragment", ARRAY_CASES)
def test_tampered_arrays_are_a_corrupt_model(fault_model: Path, tmp_path: Path, name: str, change: Any,
                                             fragment: str) -> None:
    original = _arrays(fault_model)[name]
    if isinstance(change, str):
        value = {
            "negate": lambda a: -np.abs(a) - 1, "nan": lambda a: np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a),
            "huge": lambda a: a * 1e20, "drift": lambda a: a + 1e4, "collapse": lambda a: a + 200,
            "extra_row": lambda a: np.concatenate([a, a[:1]]), "flat": lambda a: a.reshape(a.shape[0], -1),
            "reverse": lambda a: a[::-1].copy(), "empty_run": lambda a: np.column_stack([a[:, 0], a[:, 1], a[:, 1]]),
            "far": lambda a: np.concatenate([a[:-1], [[a[-1, 0], 2**30 + 100, 2**30 + 100 + a[-1, 2] - a[-1, 1]]]]),
            "ravel": lambda a: a.ravel(),
        }.get(change, lambda a: a.astype(change))(original)
        value = value.astype(original.dtype) if change in ("negate", "nan", "huge", "drift", "collapse", "reverse",
                                                           "empty_run", "far") else value
    else:
        value = change
    assert_refused(tampered(fault_model, tmp_path / "t.npz", arrays={name: value}), tmp_path, fragment)


def test_declared_sizes_that_disagree_are_refused_before_allocating(fault_model: Path, tmp_path: Path) -> None:
    # A header claiming 10^12 hinges: reading it would allocate 8 TB; it is refused from the header.
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10**12, 2)})
    model = tampered(fault_model, tmp_path / "t.npz", extra={"position_mean.npy": header.getvalue() + b"\0" * 64})
    assert_refused(model, tmp_path, "corrupt model: array 'position_mean' declares")
    # Consistent with its metadata, but far bigger than the memory budget (zeros compress 1000:1,
    # so a small file can promise a lot): refused by the estimate, before the data is read.
    _, meta = arrays_and_meta(fault_model)
    m = 10**6
    meta["model"]["hinges"] = m
    zeros = {"position_mean": (m, 2), "position_std": (m, 2), "prior_positions": (m, 2), "log_gamma_mean": (m, 1, 2),
             "log_gamma_std": (m, 1, 2), "weight_mean": (m, 1), "weight_std": (m, 1), "hinge_radius": (m,),
             "hinge_spacing": (m,)}
    bomb = tampered(fault_model, tmp_path / "bomb.npz", meta=meta,
                    arrays={name: np.zeros(shape, np.float32) for name, shape in zeros.items()})
    assert bomb.stat().st_size < 1 << 20
    result = invoke("predict", bomb, "-o", tmp_path / "p" / "map", env={"ABHM_MEMORY_LIMIT": "64M"})
    assert result.exit_code == 3, result.output
    line = error_line(result)
    assert line.startswith(f"Error: {bomb}: loading this model (1000000 hinges) would need ") and "more than" in line
    assert not (tmp_path / "p").exists()


def test_unknown_entries_are_never_decompressed(fault_model: Path, tmp_path: Path) -> None:
    # 256 MB of zeros compress to about 250 kB; the loader must not even open the entry.
    bomb = zipfile.ZipInfo("bomb.npy")
    bomb.compress_type = zipfile.ZIP_DEFLATED
    entries = entries_of(fault_model)
    with zipfile.ZipFile(tmp_path / "t.npz", "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
        with archive.open(bomb, "w") as handle:
            chunk = bytes(1 << 20)
            for _ in range(256):
                handle.write(chunk)
    import tracemalloc

    tracemalloc.start()
    arrays, _ = load_model(tmp_path / "t.npz")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert "bomb" not in arrays and peak < 20 << 20


@SETTINGS
@given(st.data())
def test_truncated_or_damaged_models_are_bad_input(fault_model: Path, tmp_path: Path, data: st.DataObject) -> None:
    raw = fault_model.read_bytes()
    kind = data.draw(st.sampled_from(["cut", "flip", "random"]))
    if kind == "cut":
        damaged = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif kind == "flip":
        at = data.draw(st.integers(0, len(raw) - 1))
        damaged = raw[:at] + bytes([raw[at] ^ data.draw(st.integers(1, 255))]) + raw[at + 1:]
    else:
        damaged = data.draw(st.binary(max_size=2000))
    path = tmp_path / "d.npz"
    path.write_bytes(damaged)
    try:
        load_model(path)
    except InputError as exc:
        assert exc.exit_code == 3 and "\n" not in exc.line()
    else:  # a flipped bit in a compressed entry's padding, or in a string: still a whole, valid model
        assert kind == "flip"


# -- checkpoints ---------------------------------------------------------------------------------
class _Marker:
    """Unpickling this creates the file ``path`` (what an attacker's payload would do)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple:
        return (open, (str(self.path), "w"))


@pytest.fixture
def interrupted_build(fault_world: Path, tmp_path: Path) -> Path:
    """A build directory with settings but no model: what --resume continues."""
    out = tmp_path / "b"
    assert invoke("build", fault_world, "-o", out, *FAULT_FAST).exit_code == 0
    (out / "model.npz").unlink()
    return out


@pytest.mark.parametrize("where", ["checkpoint.npz", "checkpoint.pt"])
@pytest.mark.parametrize("container", ["pickle", "torch.save"])
def test_a_crafted_pickle_checkpoint_never_runs(interrupted_build: Path, fault_world: Path, tmp_path: Path,
                                                where: str, container: str) -> None:
    marker = tmp_path / "pwned"
    payload = {"step": 1, "model": _Marker(marker)}
    (interrupted_build / "checkpoint.npz").unlink()
    target = interrupted_build / where
    if container == "pickle":
        target.write_bytes(pickle.dumps(payload))
    else:
        torch.save(payload, target)
    assert not marker.exists()
    result = invoke("build", fault_world, "-o", interrupted_build, "--resume")
    assert result.exit_code == 3, result.output
    line = error_line(result)
    assert line.startswith(f"Error: {target}: ") and ("pickle" in line), line
    assert not marker.exists()
    assert not (interrupted_build / "model.npz").exists()


@SETTINGS
@given(st.data())
def test_damaged_checkpoints_are_bad_input(interrupted_build: Path, data: st.DataObject) -> None:
    checkpoint = interrupted_build / "checkpoint.npz"
    raw = checkpoint.read_bytes()
    kind = data.draw(st.sampled_from(["cut", "random", "foreign", "flip"]))
    path = interrupted_build.parent / "damaged.npz"
    if kind == "cut":
        path.write_bytes(raw[: data.draw(st.integers(0, len(raw) - 1))])
    elif kind == "random":
        path.write_bytes(data.draw(st.binary(max_size=4000)))
    elif kind == "foreign":  # another abhm file, or a plain npz
        np.savez(path, x=np.arange(3))
    else:
        at = data.draw(st.integers(0, len(raw) - 1))
        path.write_bytes(raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:])
    try:
        state = load_checkpoint(path)
    except InputError as exc:
        assert exc.exit_code == 3 and exc.path == str(path) and "\n" not in exc.line()
    else:  # a flip inside array data gives a valid (if different) state: numbers only
        assert kind == "flip" and isinstance(state, dict)


def test_a_checkpoint_of_another_build_is_refused(interrupted_build: Path, fault_world: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    assert invoke("build", fault_world, "-o", other, *FAULT_FAST[:-2], "--hinge-spacing", "1.5", "--threads", "1").exit_code == 0
    shutil.copy(other / "checkpoint.npz", interrupted_build / "checkpoint.npz")
    result = invoke("build", fault_world, "-o", interrupted_build, "--resume")
    assert result.exit_code == 3 and "does not belong to this build" in error_line(result)


@pytest.mark.parametrize("skeleton", [
    {"format": "abhm-checkpoint", "version": 1, "state": {"x": {"__array__": "a9"}}},
    {"format": "abhm-checkpoint", "version": 1, "state": {"x": {"__pickle__": "a0"}}},
    {"format": "abhm-checkpoint", "version": 7, "state": {}},
    {"format": "something-else", "version": 1, "state": {}},
    {"format": "abhm-checkpoint", "version": 1, "state": {"x": {"__array__": "a0"}, "y": {"__array__": "a0"}}},
])
def test_forged_skeletons_are_refused(tmp_path: Path, skeleton: dict) -> None:
    path = tmp_path / "c.npz"
    with open(path, "wb") as handle:
        np.savez(handle, a0=np.arange(3), skeleton=np.array(json.dumps(skeleton)))
    with pytest.raises(InputError):
        load_checkpoint(path)


def test_checkpoint_round_trip_of_a_generic_state(tmp_path: Path) -> None:
    state = {"step": 3, "n": 2**70, "flags": [True, False, None], "name": "x", "nan": math.nan,
             "t": torch.arange(6, dtype=torch.float32).reshape(2, 3), "a": np.array([1, 2], np.int64),
             "scalar": np.float64(2.5), "tuple": (1, (2.0, "z")), "by_int": {0: {"__odd": 1}, "k": 2},
             "zero_d": torch.tensor(7.0)}
    save_checkpoint(tmp_path / "c.npz", state)
    back = load_checkpoint(tmp_path / "c.npz")
    assert back["step"] == 3 and back["n"] == 2**70 and back["flags"] == [True, False, None]
    assert math.isnan(back["nan"]) and back["tuple"] == (1, (2.0, "z")) and back["by_int"] == {0: {"__odd": 1}, "k": 2}
    assert torch.equal(back["t"], state["t"]) and back["zero_d"].shape == () and back["zero_d"].item() == 7.0
    assert np.array_equal(back["a"], state["a"]) and back["scalar"] == 2.5
    with np.load(tmp_path / "c.npz", allow_pickle=False) as data:  # a plain npz, readable by anyone
        assert "skeleton" in data.files
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "d.npz", {"bad": object()})
    assert listing(tmp_path) == ["c.npz"]


def test_permission_denied_inputs_are_exit_3(fault_model: Path, fault_world: Path, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.faults import deny_reading

    copy_model = tmp_path / "model.npz"
    shutil.copy(fault_model, copy_model)
    copy_log = tmp_path / "w.log"
    shutil.copy(fault_world, copy_log)
    config = tmp_path / "c.yaml"
    config.write_text("train:\n  iterations: 5\n")
    for denied in (copy_model, copy_log, config):
        with monkeypatch.context() as patch:
            deny_reading(patch, denied)
            if denied == copy_model:
                result = invoke("predict", copy_model, "-o", tmp_path / "p" / "map")
            else:
                result = invoke("build", copy_log, "-o", tmp_path / "b", "--config", config)
        assert result.exit_code == 3, result.output
        assert error_line(result) == f"Error: {denied}: permission denied"
        assert not (tmp_path / "p").exists() and not (tmp_path / "b").exists()
    _ = os, copy


def test_a_model_written_before_this_release_still_loads_and_predicts(golden: Path, tmp_path: Path) -> None:
    model = golden / "model_v0.1_tiny.npz"  # written by abhm 0.1.0 at commit ead0196
    arrays, meta = load_model(model)
    assert meta.schema_version == 1 and arrays["position_mean"].shape == (meta.model.hinges, 2)
    result = invoke("predict", model, "-o", tmp_path / "map", "--resolution", "0.25", "--bounds", "-2,-2,8,7")
    assert result.exit_code == 0, result.output
    assert len(listing(tmp_path)) == 9
    # no observation record: a warning, and cells beyond the hinges' bounds read unknown
    assert "no observation record" in result.output and "does not record its frame" in result.output
    raster = json.loads((tmp_path / "map_raster.json").read_text())
    assert raster["frame_id"] is None and "hinges' bounds" in raster["map"]["known"]
    occupancy = np.load(tmp_path / "map_occupancy.npy")
    xmin, ymin, xmax, ymax = meta.bounds
    xs = -2 + (np.arange(occupancy.shape[1]) + 0.5) * 0.25
    ys = -2 + (np.arange(occupancy.shape[0]) + 0.5) * 0.25
    outside = ((xs[None, :] < xmin - 0.25) | (xs[None, :] > xmax + 0.25)
               | (ys[:, None] < ymin - 0.25) | (ys[:, None] > ymax + 0.25))
    assert outside.any() and (np.isnan(occupancy[outside]) | (occupancy[outside] >= 0.65)).all()


def test_a_real_old_checkpoint_is_refused_not_unpickled(interrupted_build: Path, fault_world: Path,
                                                        golden: Path) -> None:
    (interrupted_build / "checkpoint.npz").unlink()
    shutil.copy(golden / "checkpoint_v0.1_torch.pt", interrupted_build / "checkpoint.pt")
    result = invoke("build", fault_world, "-o", interrupted_build, "--resume")
    assert result.exit_code == 3
    assert error_line(result) == (f"Error: {interrupted_build / 'checkpoint.pt'}: an old-format checkpoint (a torch "
                                  "pickle); abhm never unpickles, which could run code: start over with --force")
    with pytest.raises(InputError, match="old-format checkpoint"):
        load_checkpoint(golden / "checkpoint_v0.1_torch.pt")
