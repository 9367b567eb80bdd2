from __future__ import annotations

import math

import numpy as np
import pytest

from abhm_cli.baselines import counting_grid
from abhm_cli.baselines.counting_grid import CountingGrid, CountingGridSettings
from abhm_cli.errors import UsageError
from abhm_cli.raster import RasterGrid
from abhm_cli.scan import Scan
from abhm_cli.simulate import SimulationSettings, simulate

# 5 rows x 10 columns of 0.1 m cells over [0, 1) x [0, 0.5); samples every 0.05 m
RASTER = RasterGrid((0.0, 0.0, 1.0, 0.5), 0.1)


def _scan(ranges: list[float], angles: list[float] | None = None, *, x: float = 0.05, y: float = 0.25,
          theta: float = 0.0, max_range: float = math.inf, index: int = 0) -> Scan:
    angles = [0.0] * len(ranges) if angles is None else angles
    return Scan(index, 0.0, x, y, theta, np.array(angles), np.array(ranges, dtype=np.float64), max_range=max_range)


def _grid(*scans: Scan, **settings: float) -> CountingGrid:
    return CountingGrid(RASTER, CountingGridSettings(**settings)).integrate(scans)


def _row(values: np.ndarray, row: int = 2) -> list[int]:
    return values.reshape(RASTER.shape)[row].tolist()


def test_hit_cell_and_visits_up_to_half_a_cell_before_it() -> None:
    # endpoint x = 0.71 (column 7); samples at x = 0.05, 0.10, ..., 0.65 (d <= 0.66 - 0.05): columns 0..6
    grid = _grid(_scan([0.66]))
    assert _row(grid.hits) == [0, 0, 0, 0, 0, 0, 0, 1, 0, 0]
    assert _row(grid.visits) == [1, 1, 1, 1, 1, 1, 1, 0, 0, 0]   # once per beam, though two samples a cell
    assert np.flatnonzero(grid.occupied()).tolist() == [2 * 10 + 7]
    assert grid.summary()["occupied_cells"] == 1


def test_a_beam_does_not_visit_its_own_endpoint_cell() -> None:
    # endpoint x = 0.77: the last sample, x = 0.70 (d = 0.65 <= 0.72 - 0.05), lies in the endpoint's column 7,
    # which gets the beam's hit and no visit from it
    grid = _grid(_scan([0.72]))
    assert _row(grid.hits)[7] == 1 and _row(grid.visits) == [1, 1, 1, 1, 1, 1, 1, 0, 0, 0]
    assert grid.occupied().reshape(RASTER.shape)[2, 7]   # (1 + 0.5) / (1 + 0 + 1) = 0.75 >= 0.65
    # another beam passing through column 7 still visits it: (1 + 0.5) / (1 + 1 + 1) = 0.5 < 0.65
    assert not _grid(_scan([0.72]), _scan([0.86], index=1)).occupied().reshape(RASTER.shape)[2, 7]


def test_the_sample_exactly_half_a_cell_before_the_hit_counts() -> None:
    # r = 0.70: samples up to d = 0.65 inclusive, whatever the rounding of 0.65 / 0.05; the last one
    # (x = 0.70) lies in the endpoint's column 7, so it adds no visit there, and column 6 gets its one
    grid = _grid(_scan([0.70]))
    assert _row(grid.hits)[7] == 1 and _row(grid.visits) == [1, 1, 1, 1, 1, 1, 1, 0, 0, 0]


def test_rows_follow_y() -> None:
    # straight up from (0.25, 0.05): endpoint y = 0.41 (row 4), samples up to y = 0.36 (rows 0..3), column 2
    grid = _grid(_scan([0.36], x=0.25, y=0.05, theta=math.pi / 2))
    hits, visits = grid.hits.reshape(RASTER.shape), grid.visits.reshape(RASTER.shape)
    assert np.flatnonzero(hits[:, 2]).tolist() == [4] and hits.sum() == 1
    assert visits[:, 2].tolist() == [1, 1, 1, 1, 0] and visits.sum() == 4


@pytest.mark.parametrize("beams", [5, 6, 7])
def test_occupied_threshold(beams: int) -> None:
    # three beams pass through column 7 (endpoint x = 0.91, column 8), ``beams`` end in it (x = 0.71)
    grid = _grid(_scan([0.86] * 3 + [0.66] * beams))
    assert _row(grid.hits)[7] == beams and _row(grid.visits)[7] == 3
    # (beams + 0.5) / (beams + 3 + 1) >= 0.65 from 6 beams on (6.5 / 10: exactly the threshold)
    assert grid.occupied().reshape(RASTER.shape)[2, 7] == (beams >= 6)


def test_no_return_beams_visit_up_to_the_cap_and_hit_nothing() -> None:
    scan_limit = _grid(_scan([0.5], max_range=0.5), no_return_free_cap=0.3)       # the scan's own max range
    settings_limit = _grid(_scan([0.5]), max_range=0.5, no_return_free_cap=0.3)   # samples.max_range
    for grid in (scan_limit, settings_limit):
        assert grid.hits.sum() == 0 and grid.beams_no_return == 1
        assert _row(grid.visits) == [1, 1, 1, 1, 0, 0, 0, 0, 0, 0]                  # x <= 0.05 + 0.3
    short = _grid(_scan([0.2], max_range=0.2), no_return_free_cap=10.0)            # cap beyond the range
    assert _row(short.visits) == [1, 1, 1, 0, 0, 0, 0, 0, 0, 0]                    # x <= 0.25


def test_invalid_ranges_and_poses_are_skipped() -> None:
    grid = _grid(_scan([math.nan, math.inf, 0.0, -1.0, 0.66]),
                 _scan([0.66], x=math.nan, index=1))
    assert grid.beams_used == 1 and grid.scans_used == 1
    assert grid.hits.sum() == 1 and grid.visits.sum() == 7


def test_cells_off_the_raster_are_ignored() -> None:
    grid = _grid(_scan([2.0]))                          # endpoint x = 2.05, outside
    assert grid.hits.sum() == 0 and _row(grid.visits) == [1] * 10
    behind = _grid(_scan([0.3], theta=math.pi))          # towards negative x
    assert behind.hits.sum() == 0 and behind.visits.sum() == 1


def test_chunks_and_batches_do_not_change_the_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    sim = simulate(SimulationSettings(width=10, height=7, scans=40, beams=61, seed=3))
    raster = RasterGrid((0.0, 0.0, 10.0, 7.0), 0.05)
    whole = CountingGrid(raster).integrate(sim.scans)
    monkeypatch.setattr(counting_grid, "CHUNK_SAMPLES", 1000)
    monkeypatch.setattr(counting_grid, "BATCH_SCANS", 7)
    parts = CountingGrid(raster).integrate(sim.scans)
    np.testing.assert_array_equal(whole.hits, parts.hits)
    np.testing.assert_array_equal(whole.visits, parts.visits)
    assert whole.scans_used == 40 and whole.occupied().sum() > 100


def test_simulated_walls_are_thin_and_on_the_truth() -> None:
    sim = simulate(SimulationSettings(width=10, height=7, scans=60, seed=1))
    truth = sim.truth
    grid = CountingGrid(RasterGrid(truth.bounds, truth.resolution)).integrate(sim.scans)
    occupied = grid.occupied()
    assert occupied.sum() > 300
    # on cells the truth calls occupied, or the free cell right in front of one (1 cm range noise)
    near = truth.occupied.copy()
    near[1:] |= truth.occupied[:-1]
    near[:-1] |= truth.occupied[1:]
    near[:, 1:] |= truth.occupied[:, :-1]
    near[:, :-1] |= truth.occupied[:, 1:]
    assert (occupied & near).sum() / occupied.sum() > 0.99
    p = grid.probability()
    assert p.dtype == np.float32 and p[~grid.observed()].tolist() == [0.5] * int((~grid.observed()).sum())


def test_memory_is_checked_before_allocating(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ABHM_MEMORY_LIMIT", "1M")
    with pytest.raises(UsageError, match="counting grid of 20000 x 20000 cells would need"):
        CountingGrid(RasterGrid((0.0, 0.0, 1000.0, 1000.0), 0.05))


def test_bad_settings() -> None:
    with pytest.raises(UsageError, match="max_range must be positive"):
        CountingGrid(RASTER, CountingGridSettings(max_range=math.inf))
