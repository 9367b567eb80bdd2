"""The observation record: exact traversal, runs, point and raster queries, memory that follows the area."""

from __future__ import annotations

import numpy as np
import pytest

from abhm_cli.config import SampleSettings
from abhm_cli.observation import BoundsCoverage, ObservationBuilder, ObservationRecord, observe_samples
from abhm_cli.raster import RasterGrid
from abhm_cli.samples import build_samples
from abhm_cli.scan import LabelledPoints, Samples, Scan


def cells_of(record: ObservationRecord) -> set[tuple[int, int]]:
    return {(int(r), c) for r, s, e in record.runs for c in range(int(s), int(e))}


def random_segments(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    return rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), np.cos(angle), np.sin(angle), rng.uniform(0, 3, n)


def test_traversal_holds_every_cell_a_segment_passes_through() -> None:
    ox, oy, dx, dy, length = random_segments(300, 0)
    builder = ObservationBuilder(0.1)
    builder.add_segments(ox, oy, dx, dy, length)
    record = builder.record()
    dense = set()
    for i in range(len(ox)):
        d = np.linspace(0.0, length[i], int(length[i] / 0.0005) + 2)
        dense |= set(zip(np.floor((oy[i] + d * dy[i]) / 0.1).astype(int).tolist(),
                         np.floor((ox[i] + d * dx[i]) / 0.1).astype(int).tolist()))
    found = cells_of(record)
    assert dense <= found                       # nothing the segments pass through is missed ...
    assert len(found - dense) <= 0.002 * len(found)  # ... and only cells they graze at a corner are added
    assert record.cells == len(found) and builder.segments == 300


def test_runs_are_sorted_disjoint_and_validated() -> None:
    record = ObservationRecord.from_cells(1.0, [(0, 0), (0, 1), (0, 5), (2, 3), (-1, -4), (0, 2)])
    assert record.runs.tolist() == [[-1, -4, -3], [0, 0, 3], [0, 5, 6], [2, 3, 4]]
    record.validate()
    for bad in ([[0, 3, 3]], [[1, 0, 2], [0, 0, 2]], [[0, 0, 3], [0, 2, 5]]):
        with pytest.raises(ValueError):
            ObservationRecord(1.0, np.array(bad, dtype=np.int32)).validate()
    with pytest.raises(ValueError):
        ObservationRecord(1.0, np.zeros((1, 2), dtype=np.int32)).validate()


def test_points_and_rasters_query_the_same_cells() -> None:
    ox, oy, dx, dy, length = random_segments(200, 1)
    builder = ObservationBuilder(0.05)
    builder.add_segments(ox, oy, dx, dy, length)
    record = builder.record()
    found = cells_of(record)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-6, 6, (20000, 2))
    expected = [(int(np.floor(y / 0.05)), int(np.floor(x / 0.05))) in found for x, y in pts]
    assert record.contains(pts).tolist() == expected
    # a raster aligned to the record's cells: the fractions are 0 or 1, equal to the cells
    grid = RasterGrid((-6.0, -6.0, 6.0, 6.0), 0.05)
    fractions = record.fractions(grid)
    dense = np.zeros(grid.shape, dtype=bool)
    for r, c in found:
        dense[r + 120, c + 120] = True
    np.testing.assert_allclose(fractions, dense, atol=1e-6)
    np.testing.assert_array_equal(record.fractions(grid, slice(40, 90)), fractions[40:90])


@pytest.mark.parametrize("resolution,origin", [(0.2, (-6.013, -5.97)), (0.013, (-1.003, -0.99)), (0.07, (0.0, 0.01))])
def test_fractions_are_the_observed_share_of_each_cell(resolution: float, origin: tuple[float, float]) -> None:
    record = ObservationRecord.from_cells(0.05, [(r, c) for r in range(-20, 20) for c in range(-20, 20)
                                                 if (r * 7 + c * 3) % 5 < 3])
    grid = RasterGrid((*origin, origin[0] + 2.0, origin[1] + 2.0), resolution)
    fractions = record.fractions(grid)
    xs, ys = grid.axis_centres()
    sub = (np.arange(50) + 0.5) / 50 * resolution - resolution / 2
    for i in range(0, grid.shape[0], max(1, grid.shape[0] // 6)):
        for j in range(0, grid.shape[1], max(1, grid.shape[1] // 6)):
            gx, gy = np.meshgrid(xs[j] + sub, ys[i] + sub)
            share = record.contains(np.stack([gx.ravel(), gy.ravel()], axis=1)).mean()
            assert abs(share - fractions[i, j]) <= 0.025  # the 50 x 50 sampling's own resolution


def test_memory_follows_the_observed_area_not_its_bounding_box() -> None:
    builder = ObservationBuilder(0.05)
    builder.add_segments(np.zeros(100), np.zeros(100), np.ones(100), np.zeros(100), np.full(100, 5.0))
    builder.add_segments(np.array([1e6]), np.array([-1e6]), np.array([0.0]), np.array([1.0]), np.array([2.0]))
    record = builder.record()
    # 101 cells along the x axis and 41 far away: two runs and one run per far row, not a 20 M x 20 M box
    assert record.cells == 101 + 41 and record.runs.shape == (42, 3) and record.nbytes() == 42 * 12
    assert record.contains(np.array([[1e6 + 0.01, -1e6 + 1.0], [5e5, 0.0]])).tolist() == [True, False]
    far = record.fractions(RasterGrid((1e6 - 1, -1e6 - 1, 1e6 + 1, -1e6 + 3), 0.5))
    assert far.sum() == pytest.approx(41 * 0.05 * 0.05 / 0.25)


def test_cells_beyond_the_int32_keys_are_dropped_and_counted() -> None:
    builder = ObservationBuilder(0.05)
    builder.add_segments(np.array([1e9, np.nan]), np.array([0.0, 0.0]), np.array([1.0, 1.0]), np.array([0.0, 0.0]),
                         np.array([1.0, 1.0]))
    builder.add_points(np.array([1e12, 0.01]), np.array([0.0, 0.01]))
    assert builder.dropped == 3 and builder.record().cells == 1


def test_samples_observe_up_to_the_endpoint_and_no_returns_up_to_the_cap() -> None:
    angles = np.array([0.0, np.pi / 2])
    scan = Scan(0, 0.0, 0.0, 0.0, 0.0, angles, np.array([2.0, 30.0]), max_range=30.0)
    settings = SampleSettings(max_range=30.0, no_return_free_cap=4.0, hit_margin=0.1)
    record = observe_samples(build_samples(iter([scan]), settings), 0.1)
    hit = record.contains(np.array([[1.95, 0.05], [2.05, 0.05], [2.15, 0.05]]))
    assert hit.tolist() == [True, True, False]               # the wall's cell holds the endpoint; behind it: not
    along = record.contains(np.array([[0.05, 3.95], [0.05, 4.05], [0.05, 10.0]]))
    assert along.tolist() == [True, True, False]             # the no-return beam sweeps to the 4 m cap only
    points = Samples(LabelledPoints(np.zeros(2), np.array([5.0, -3.0]), np.array([5.0, 1.0]), np.array([1, 0])))
    assert observe_samples(points, 0.1).cells == 2           # labelled points observe their cells


def test_bounds_coverage_of_a_model_without_a_record() -> None:
    coverage = BoundsCoverage((0.0, 0.0, 1.0, 1.0))
    assert coverage.contains(np.array([[0.5, 0.5], [1.5, 0.5]])).tolist() == [True, False]
    fractions = coverage.fractions(RasterGrid((-0.25, 0.0, 1.25, 0.5), 0.5))
    np.testing.assert_allclose(fractions, [[0.5, 1.0, 0.5]])


def test_union_of_overlapping_records_is_the_record_of_their_cells() -> None:
    rng = np.random.default_rng(3)
    parts = []
    every: set[tuple[int, int]] = set()
    for _ in range(5):  # overlapping, touching and disjoint runs over a few rows, as tiles give
        cells = {(int(r), int(c)) for r, c in zip(rng.integers(-4, 5, 300), rng.integers(-20, 20, 300))}
        every |= cells
        parts.append(ObservationRecord.from_cells(0.1, cells).runs)
    union = ObservationRecord.union(0.1, parts)
    union.validate()
    assert np.array_equal(union.runs, ObservationRecord.from_cells(0.1, every).runs)
    # runs that touch end to start join into one; an empty list is an empty record
    joined = ObservationRecord.union(0.1, [np.array([[2, 0, 5]], np.int32), np.array([[2, 5, 9], [3, 0, 1]], np.int32)])
    assert joined.runs.tolist() == [[2, 0, 9], [3, 0, 1]]
    assert ObservationRecord.union(0.1, []).runs.shape == (0, 3)


@pytest.mark.parametrize("box", [(-5.0, -5.0, 5.0, 5.0), (-1.0, -0.5, 1.0, 0.5), (100.0, 100.0, 101.0, 101.0)])
def test_the_bitmap_over_a_box_records_what_the_sorted_keys_record(box: tuple[float, float, float, float]) -> None:
    """A box around the data (the bitmap), one that holds part of it (the rest as keys), one beside it."""
    ox, oy, dx, dy, length = random_segments(3000, seed=5)
    px, py = np.random.default_rng(6).uniform(-4, 4, (2, 500))
    plain, boxed = ObservationBuilder(0.05), ObservationBuilder(0.05, box)
    assert boxed._bitmap is not None
    for builder in (plain, boxed):
        builder.add_segments(ox, oy, dx, dy, length)
        builder.add_points(px, py)
    assert np.array_equal(plain.record().runs, boxed.record().runs)


def test_samples_are_recorded_through_the_bitmap_when_their_box_is_small() -> None:
    rng = np.random.default_rng(2)
    scans = [Scan(i, 0.1 * i, float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), float(rng.uniform(0, 6)),
                  np.linspace(-1.5, 1.5, 61), rng.uniform(0.5, 6.0, 61).astype(np.float32), max_range=5.0)
             for i in range(40)]
    samples = build_samples(iter(scans), SampleSettings(), None)
    record = observe_samples(samples, 0.05)
    builder = ObservationBuilder(0.05)
    beams = samples.beams
    assert beams is not None
    length = np.where(beams.hit, beams.r, np.minimum(beams.r, np.float32(beams.no_return_free_cap)))
    builder.add_segments(beams.scan_x[beams.scan], beams.scan_y[beams.scan], beams.dx, beams.dy, length)
    builder.add_points(samples.points.x, samples.points.y)
    assert record.cells > 0 and np.array_equal(record.runs, builder.record().runs)
