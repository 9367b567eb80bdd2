from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.formats.ground_truth import Door, GroundTruth, load_ground_truth, save_ground_truth


def _truth() -> GroundTruth:
    occupied = np.zeros((4, 5), dtype=bool)
    occupied[0, 1] = True          # lowest-y row, second column
    occupied[3, 4] = True
    observed = np.zeros_like(occupied)
    observed[:2, :] = True
    return GroundTruth(occupied, observed, 0.5, (-1.0, 2.0), world="rooms", seed=7)


def _tiny_module():
    path = Path(__file__).resolve().parent.parent / "formats" / "samples" / "make_ground_truth_tiny.py"
    spec = importlib.util.spec_from_file_location("make_ground_truth_tiny", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write_npz(path: Path, meta: object = None, **arrays: np.ndarray) -> Path:
    base = {"occupied": np.zeros((2, 3), np.uint8), "observed": np.ones((2, 3), np.uint8)}
    base.update(arrays)
    if meta is None:
        meta = {"schema": 1, "resolution": 0.1, "origin": [0.0, 0.0], "world": "", "seed": None}
    if not isinstance(meta, np.ndarray):
        meta = np.array(json.dumps(meta) if not isinstance(meta, str) else meta)
    with open(path, "wb") as handle:
        np.savez(handle, meta=meta, **base)
    return path


# ------------------------------------------------------------------------------ conventions


def test_occupancy_at_row_zero_is_lowest_y_and_columns_follow_x() -> None:
    truth = _truth()
    pts = np.array([
        [-1.0 + 0.75, 2.0 + 0.25],   # row 0, col 1: occupied
        [-1.0 + 0.75, 2.0 + 1.75],   # row 3, col 1: free (a flipped raster would say occupied)
        [-1.0 + 2.25, 2.0 + 1.75],   # row 3, col 4: occupied
        [-1.0 + 0.25, 2.0 + 0.25],   # row 0, col 0: free
    ])
    assert truth.occupancy_at(pts).tolist() == [1, 0, 1, 0]
    assert truth.occupancy_at(pts).dtype == np.uint8


def test_occupancy_at_edges_outside_and_nan() -> None:
    truth = _truth()
    pts = np.array([
        [-0.5, 2.0],                 # on the left edge of col 1, bottom edge of row 0 -> (0, 1)
        [-0.5 - 1e-9, 2.0],          # just left of it -> (0, 0), free
        [-1.0 - 1e-9, 2.1],          # outside (x) -> 0
        [0.0, 1.99],                 # outside (y) -> 0
        [1.5, 4.0],                  # the far corner is outside (half-open cells)
        [np.nan, 2.1],
    ])
    assert truth.occupancy_at(pts).tolist() == [1, 0, 0, 0, 0, 0]
    assert truth.observed_at(pts).tolist() == [True, True, False, False, False, False]


def test_observed_at_and_bounds() -> None:
    truth = _truth()
    assert truth.bounds == (-1.0, 2.0, 1.5, 4.0)
    pts = np.array([[0.0, 2.2], [0.0, 2.7], [0.0, 3.2]])
    assert truth.observed_at(pts).tolist() == [True, True, False]


# ---------------------------------------------------------------------------------- sampling


def test_sample_points_natural_proportion_in_observed_cells() -> None:
    truth = _truth()
    xy, labels = truth.sample_points(4000, seed=3)
    assert xy.shape == (4000, 2) and labels.shape == (4000,) and labels.dtype == np.uint8
    assert truth.observed_at(xy).all()
    np.testing.assert_array_equal(labels, truth.occupancy_at(xy))
    # 1 occupied cell among 10 observed ones
    assert 0.07 < labels.mean() < 0.13
    xmin, ymin, xmax, ymax = truth.bounds
    assert xy[:, 0].min() >= xmin and xy[:, 0].max() < xmax and xy[:, 1].max() < 2.0 + 1.0


def test_sample_points_jitters_inside_cells_and_is_seeded() -> None:
    truth = _truth()
    a, la = truth.sample_points(500, seed=1)
    b, lb = truth.sample_points(500, seed=1)
    c, _ = truth.sample_points(500, seed=2)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(la, lb)
    assert not np.array_equal(a, c)
    frac = np.mod((a - np.array(truth.origin)) / truth.resolution, 1.0)
    assert frac.std() > 0.2                  # spread over the cell, not at its centre


def test_sample_points_stratified_and_all_cells() -> None:
    truth = _truth()
    xy, labels = truth.sample_points(1000, seed=0, occupied_fraction=0.3)
    assert int(labels.sum()) == 300
    np.testing.assert_array_equal(labels, truth.occupancy_at(xy))
    assert truth.observed_at(xy).all()
    assert 0 < labels[:500].sum() < 300      # shuffled, not sorted by label
    xy_all, labels_all = truth.sample_points(2000, seed=0, observed_only=False, occupied_fraction=0.5)
    assert not truth.observed_at(xy_all).all()
    assert int(labels_all.sum()) == 1000
    assert truth.occupancy_at(xy_all[labels_all == 1]).all()


def test_sample_points_without_candidates_raises() -> None:
    truth = _truth()
    truth.observed[:] = False
    with pytest.raises(ValueError, match="no candidate cells"):
        truth.sample_points(5, seed=0)
    truth.observed[0, 0] = True              # one free observed cell, no occupied one
    with pytest.raises(ValueError, match="no occupied cells"):
        truth.sample_points(5, seed=0, occupied_fraction=0.5)
    xy, labels = truth.sample_points(0, seed=0)
    assert xy.shape == (0, 2) and labels.shape == (0,)


# --------------------------------------------------------------------------- save and load


def test_round_trip_keeps_arrays_meta_and_exact_name(tmp_path: Path) -> None:
    truth = _truth()
    path = tmp_path / "out" / "truth.gt"               # no .npz suffix: must not be appended
    save_ground_truth(path, truth)
    assert path.is_file() and sorted(p.name for p in path.parent.iterdir()) == ["truth.gt"]
    back = load_ground_truth(path)
    np.testing.assert_array_equal(back.occupied, truth.occupied)
    np.testing.assert_array_equal(back.observed, truth.observed)
    assert back.occupied.dtype == bool and back.observed.dtype == bool
    assert (back.resolution, back.origin, back.world, back.seed) == (0.5, (-1.0, 2.0), "rooms", 7)


def test_file_layout_is_plain_uint8_and_json(tmp_path: Path) -> None:
    path = tmp_path / "t.npz"
    save_ground_truth(path, _truth())
    with np.load(path, allow_pickle=False) as data:
        assert sorted(data.files) == ["meta", "observed", "occupied"]
        assert data["occupied"].dtype == np.uint8 and data["observed"].dtype == np.uint8
        assert data["meta"].shape == () and data["meta"].dtype.kind == "U"
        meta = json.loads(str(data["meta"][()]))
    assert meta == {"schema": 2, "resolution": 0.5, "origin": [-1.0, 2.0], "world": "rooms", "seed": 7, "doors": []}


def test_doors_round_trip(tmp_path: Path) -> None:
    truth = _truth()
    truth.doors = [Door((0.25, 2.5), (0.0, 1.0), 0.8, 0.2), Door((1.0, 3.0), (1.0, 0.0), 0.7, 0.15)]
    save_ground_truth(tmp_path / "t.npz", truth)
    assert load_ground_truth(tmp_path / "t.npz").doors == truth.doors


def test_schema_1_files_load_without_doors(tmp_path: Path) -> None:
    truth = load_ground_truth(_write_npz(tmp_path / "old.npz"))
    assert truth.doors is None and truth.shape == (2, 3)


def test_door_across_is_normalised(tmp_path: Path) -> None:
    meta = {"schema": 2, "resolution": 0.1, "origin": [0, 0], "doors": [
        {"centre": [1, 2], "across": [0, -3], "width": 0.9, "depth": 0.1}]}
    assert load_ground_truth(_write_npz(tmp_path / "d.npz", meta=meta)).doors == [Door((1.0, 2.0), (0.0, -1.0), 0.9, 0.1)]


def test_save_replaces_existing_file_atomically(tmp_path: Path) -> None:
    path = tmp_path / "t.npz"
    path.write_bytes(b"old")
    save_ground_truth(path, _truth())
    assert load_ground_truth(path).occupied[0, 1]
    assert [p.name for p in tmp_path.iterdir()] == ["t.npz"]


def test_golden_schema_1_file_still_loads(golden: Path) -> None:
    old = load_ground_truth(golden / "ground_truth_tiny_schema1.npz")
    expected = _tiny_module().tiny_truth()
    expected.occupied[2, 0] = True         # schema 1 predates the door
    np.testing.assert_array_equal(old.occupied, expected.occupied)
    np.testing.assert_array_equal(old.observed, expected.observed)
    assert old.doors is None and (old.resolution, old.origin) == (0.25, (-1.0, 2.0))


def test_golden_file_loads_to_the_expected_arrays(golden: Path) -> None:
    path = golden / "ground_truth_tiny.npz"
    assert path.stat().st_size < 20_000
    truth = load_ground_truth(path)
    expected = _tiny_module().tiny_truth()
    np.testing.assert_array_equal(truth.occupied, expected.occupied)
    np.testing.assert_array_equal(truth.observed, expected.observed)
    assert truth.shape == (6, 8)
    assert (truth.resolution, truth.origin, truth.world, truth.seed) == (0.25, (-1.0, 2.0), "hand-made", None)
    assert truth.doors == expected.doors == [Door((-0.875, 2.625), (1.0, 0.0), 0.25, 0.25)]
    # conventions, independently of the script: wall on the lowest-y row and lowest-x column (its door
    # at row 2), the lone obstacle at (row 3, col 5) = x in [0.25, 0.5), y in [2.75, 3.0)
    assert truth.occupied[0].all() and not truth.occupied[5].any()
    assert int(truth.occupied.sum()) == 8 + 3 + 1 and not truth.occupancy_at(np.array([truth.doors[0].centre]))[0]
    assert truth.occupancy_at(np.array([[0.3, 2.8], [0.3, 3.1], [0.1, 2.8], [-0.9, 2.1]])).tolist() == [1, 0, 0, 1]
    assert truth.observed_at(np.array([[0.3, 2.8], [0.9, 2.8], [0.0, 3.4]])).tolist() == [True, False, False]


# ------------------------------------------------------------------------------ bad input


def _assert_input_error(path: Path, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        load_ground_truth(path)
    assert info.value.path == str(path)


def test_missing_file_and_directory(tmp_path: Path) -> None:
    _assert_input_error(tmp_path / "nope.npz", "no such file")
    _assert_input_error(tmp_path, "is a directory")
    with pytest.raises(InputError) as info:
        load_ground_truth(tmp_path)
    assert info.value.message == "is a directory, not a ground-truth .npz file"


@pytest.mark.parametrize(
    ("content", "match"),
    [(b"", "not a zip file"), (b"hello, not a zip", "not a zip file"), (b"PK\x03\x04garbage", "corrupt .npz archive")],
)
def test_not_an_npz(tmp_path: Path, content: bytes, match: str) -> None:
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    _assert_input_error(path, match)


def test_truncated_archive(tmp_path: Path) -> None:
    good = tmp_path / "good.npz"
    save_ground_truth(good, _truth())
    bad = tmp_path / "bad.npz"
    bad.write_bytes(good.read_bytes()[:-60])
    _assert_input_error(bad, "corrupt .npz archive")


def test_bare_npy(tmp_path: Path) -> None:
    path = tmp_path / "a.npz"
    with open(path, "wb") as handle:
        np.save(handle, np.zeros((2, 2), np.uint8))
    _assert_input_error(path, "not an .npz archive: a bare .npy array")


def test_missing_arrays(tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    with open(path, "wb") as handle:
        np.savez(handle, occupied=np.zeros((2, 2), np.uint8))
    _assert_input_error(path, "missing array.*observed, meta")


def test_pickled_meta_is_refused(tmp_path: Path) -> None:
    path = _write_npz(tmp_path / "p.npz", meta=np.array([{"schema": 1}], dtype=object))
    _assert_input_error(path, "pickled")


@pytest.mark.parametrize(
    ("meta", "match"),
    [
        ("not json", "meta is not valid JSON"),
        ([1, 2], "meta must be a JSON object"),
        ({"schema": 3, "resolution": 0.1, "origin": [0, 0]}, "unsupported ground-truth schema 3 .this abhm reads 1 and 2"),
        ({"schema": 2, "resolution": 0.1, "origin": [0, 0]}, "meta doors must be a list"),
        ({"schema": 2, "resolution": 0.1, "origin": [0, 0], "doors": [{"centre": [0, 0], "across": [0, 0],
                                                                         "width": 1, "depth": 0.1}]}, r"doors\[0\]"),
        ({"schema": 2, "resolution": 0.1, "origin": [0, 0], "doors": [{"centre": [0, 0], "across": [1, 0],
                                                                         "width": -1, "depth": 0.1}]}, r"width > 0"),
        ({"schema": 2, "resolution": 0.1, "origin": [0, 0], "doors": [{"centre": [0], "across": [1, 0],
                                                                         "width": 1, "depth": 0.1}]}, r"doors\[0\]"),
        ({"resolution": 0.1, "origin": [0, 0]}, "unsupported ground-truth schema None"),
        ({"schema": 1, "resolution": -0.05, "origin": [0, 0]}, "resolution must be a positive number"),
        ({"schema": 1, "resolution": "0.1", "origin": [0, 0]}, "resolution must be a positive number"),
        ({"schema": 1, "resolution": 0.1, "origin": [0.0]}, r"origin must be \[x, y\]"),
        ({"schema": 1, "resolution": 0.1, "origin": [0.0, "a"]}, r"origin must be \[x, y\]"),
        ({"schema": 1, "resolution": 0.1, "origin": [0, 0], "seed": 1.5}, "seed an integer"),
    ],
)
def test_bad_meta(tmp_path: Path, meta: object, match: str) -> None:
    _assert_input_error(_write_npz(tmp_path / "b.npz", meta=meta), match)


def test_meta_must_be_a_scalar_string(tmp_path: Path) -> None:
    _assert_input_error(_write_npz(tmp_path / "b.npz", meta=np.array([1.0])), "0-d unicode array")


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"occupied": np.zeros((2, 3), np.float64)}, "occupied must be uint8, not float64"),
        ({"occupied": np.full((2, 3), 255, np.uint8)}, "values other than 0 and 1"),
        ({"observed": np.zeros((3, 2), np.uint8)}, r"occupied \(2, 3\) and observed \(3, 2\) differ"),
        ({"occupied": np.zeros(6, np.uint8)}, "non-empty 2-D array"),
        ({"observed": np.zeros((0, 3), np.uint8)}, "non-empty 2-D array"),
    ],
)
def test_bad_rasters(tmp_path: Path, arrays: dict[str, np.ndarray], match: str) -> None:
    _assert_input_error(_write_npz(tmp_path / "r.npz", **arrays), match)


def test_bool_rasters_are_accepted(tmp_path: Path) -> None:
    path = _write_npz(tmp_path / "ok.npz", occupied=np.eye(2, 3, dtype=bool), observed=np.ones((2, 3), bool))
    truth = load_ground_truth(path)
    assert truth.occupied.tolist() == [[True, False, False], [False, True, False]]
    assert truth.resolution == 0.1 and truth.origin == (0.0, 0.0) and truth.seed is None


def test_any_corrupted_byte_gives_input_error_or_loads(golden: Path, tmp_path: Path) -> None:
    good = (golden / "ground_truth_tiny.npz").read_bytes()
    path = tmp_path / "c.npz"
    errors = 0
    for i in range(len(good)):
        bad = bytearray(good)
        bad[i] ^= 0xFF
        path.write_bytes(bytes(bad))
        try:
            load_ground_truth(path)
        except InputError:
            errors += 1
    assert errors > len(good) // 2
