from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from abhm_cli import metrics
from abhm_cli.baselines.ogm import OccupancyGrid, OccupancyGridSettings, _traverse
from abhm_cli.errors import UsageError
from abhm_cli.scan import Scan


def _wall_scan(x_wall: float = 5.0, beams: int = 61) -> Scan:
    """A laser at the origin facing +x, beams over +-30 deg hitting the wall x = x_wall."""
    angles = np.deg2rad(np.linspace(-30, 30, beams))
    return Scan(0, 0.0, 0.0, 0.0, 0.0, angles, x_wall / np.cos(angles))


def test_wall_hits_occupied_beams_free_unseen_half() -> None:
    grid = OccupancyGrid(OccupancyGridSettings(resolution=0.1), (-1.0, -5.0, 7.0, 5.0))
    grid.integrate([_wall_scan()])
    wall = grid.probability(np.array([[5.05, 0.05], [5.05, 1.55], [5.05, -2.05], [5.05, 2.85]]))
    assert (wall > 0.5).all()
    # Only the +30 deg beam ends in the cell at y = 5 tan 30 = 2.887 and crosses (3.897, 2.25).
    assert wall[3] == pytest.approx(1 - 1 / (1 + np.exp(0.85)))
    beam = grid.probability(np.array([[1.05, 0.05], [3.05, 0.05], [4.85, 0.05], [0.05, 0.05], [3.897, 2.25]]))
    assert (beam < 0.5).all()
    assert beam[4] == pytest.approx(1 - 1 / (1 + np.exp(-0.4)))  # one beam updates a cell once
    unseen = grid.probability(np.array([[6.5, 0.0], [-0.5, 3.0], [2.0, -4.5], [100.0, 0.0]]))
    assert (unseen == 0.5).all()


def test_raster_orientation_and_origin() -> None:
    grid = OccupancyGrid(OccupancyGridSettings(resolution=0.5), (-2.0, 10.0, 2.0, 14.0))
    assert grid.origin == (-2.0, 10.0)
    assert grid.raster().shape == (8, 8)
    # A beam straight up from the lower-left hits near the top: the hit is in the last raster row.
    grid.integrate([Scan(0, 0.0, -1.75, 10.25, np.pi / 2, np.array([0.0]), np.array([3.5]))])
    raster = grid.raster()
    assert raster[7, 0] > 0.5 and (raster[:7, 0] < 0.5).all() and (raster[:, 1:] == 0.5).all()


def test_no_return_and_bad_ranges() -> None:
    settings = OccupancyGridSettings(resolution=0.1, max_range=40.0, no_return_free_cap=2.0)
    grid = OccupancyGrid(settings, (-1.0, -1.0, 50.0, 1.0))
    ranges = np.array([45.0, np.nan, np.inf, 0.0, -1.0])
    grid.integrate([Scan(0, 0.0, 0.05, 0.05, 0.0, np.zeros(5), ranges)])
    p = grid.probability(np.array([[1.95, 0.05], [2.15, 0.05], [40.05, 0.05], [45.05, 0.05]]))
    assert p[0] < 0.5                 # free up to the cap
    assert (p[1:] == 0.5).all()       # nothing beyond it, no hit at 45 m
    assert grid.beams_skipped == 4 and grid.beams_used == 1
    # A scan without a pose or with NaN beam angles contributes nothing.
    grid.integrate([Scan(1, 1.0, np.nan, 0.0, 0.0, np.zeros(2), np.ones(2)),
                    Scan(2, 2.0, 0.05, 0.05, 0.0, np.array([np.nan]), np.ones(1))])
    assert grid.beams_skipped == 7 and grid.scans_used == 1
    assert (grid.raster() <= 0.5).all()
    # The scan's own max_range counts too.
    grid2 = OccupancyGrid(settings, (-1.0, -1.0, 50.0, 1.0))
    grid2.integrate([Scan(0, 0.0, 0.05, 0.05, 0.0, np.zeros(1), np.array([8.0]), max_range=8.0)])
    assert grid2.probability(np.array([[8.05, 0.05]]))[0] == 0.5


def test_log_odds_are_clamped() -> None:
    settings = OccupancyGridSettings(resolution=0.1, l_max=2.0)
    grid = OccupancyGrid(settings, (-1.0, -1.0, 3.0, 1.0))
    scan = Scan(0, 0.0, 0.05, 0.05, 0.0, np.zeros(1), np.array([2.0]))
    grid.integrate([scan] * 10)
    assert grid.logodds.max() == 2.0
    assert grid.logodds.min() == pytest.approx(-4.0)  # 10 * -0.4, within l_min = -5


def test_traversal_matches_dense_sampling() -> None:
    rng = np.random.default_rng(1)
    ou, ov = 20.3, 17.8
    angle = rng.uniform(-np.pi, np.pi, 200)
    length = rng.uniform(0.1, 15.0, 200)
    du, dv = length * np.cos(angle), length * np.sin(angle)
    beam, cells = _traverse(ou, ov, du, dv, 64, 64)
    for b in range(200):
        t = np.linspace(0.0, 1.0, 20001)
        dense = set((np.floor(ov + t * dv[b]) * 64 + np.floor(ou + t * du[b])).astype(int).tolist())
        mine = cells[beam == b].tolist()
        assert len(mine) == len(set(mine))  # each cell once per beam
        # Dense sampling can only miss corner clips, never invent cells.
        assert dense <= set(mine) and len(set(mine) - dense) <= 2


@pytest.mark.parametrize("du, dv", [(5.0, 5.0), (-5.0, 5.0), (5.0, -5.0), (-5.0, -5.0)])
def test_traversal_through_grid_corners_is_diagonal(du: float, dv: float) -> None:
    beam, cells = _traverse(10.0, 10.0, np.array([du]), np.array([dv]), 32, 32)
    first_col, first_row = (10 if du > 0 else 9), (10 if dv > 0 else 9)
    expected = {(first_row + int(np.sign(dv)) * k) * 32 + first_col + int(np.sign(du)) * k for k in range(5)}
    assert set(cells.tolist()) == expected  # no cell merely touched at a corner


def test_diagonal_beam_updates_each_cell_once() -> None:
    grid = OccupancyGrid(OccupancyGridSettings(resolution=1.0), (0.0, 0.0, 10.0, 10.0))
    grid.integrate([Scan(0, 0.0, 1.0, 1.0, np.pi / 4, np.zeros(1), np.array([4.0 * np.sqrt(2) + 0.5]))])
    values = np.round(grid.logodds, 6)
    # cos(pi/4) and sin(pi/4) may differ in their last bit (numpy 1.x and 2.x compute them apart), so
    # the beam may graze the cells beside each corner too; every cell it meets is updated once
    assert set(values[values != 0].tolist()) <= {-0.4, 0.85} and values[5, 5] == 0.85
    assert [values[i, i] for i in range(1, 5)] == [-0.4] * 4 and np.count_nonzero(values == 0.85) == 1


def test_bad_settings_raise() -> None:
    with pytest.raises(UsageError):
        OccupancyGrid(OccupancyGridSettings(resolution=0.0), (0, 0, 1, 1))
    with pytest.raises(UsageError):
        OccupancyGrid(OccupancyGridSettings(), (0, 0, 0, 1))
    with pytest.raises(UsageError):
        OccupancyGrid(OccupancyGridSettings(max_range=float("inf")), (0, 0, 1, 1))


def test_900_scans_of_180_beams_integrate_every_beam() -> None:
    rng = np.random.default_rng(0)
    angles = np.deg2rad(np.arange(180) - 90.0)
    scans = [Scan(i, float(i), rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi),
                  angles, rng.uniform(0.2, 40.0, 180)) for i in range(900)]
    grid = OccupancyGrid(OccupancyGridSettings(), (-50.0, -50.0, 50.0, 50.0))
    grid.integrate(scans)
    assert grid.beams_used == 900 * 180


def _intel_scans(log: Path) -> list[Scan]:
    """FLASER lines of the Intel log, Ramos & Ott's beam angles (kept local: no reader dependency)."""
    scans = []
    for line in log.read_text().splitlines():
        f = line.split()
        if not f or f[0] != "FLASER":
            continue
        n = int(f[1])
        x, y, theta = (float(v) for v in f[2 + n:5 + n])
        angles = -np.pi / 2 + np.arange(n) * np.pi / n
        scans.append(Scan(len(scans), float(f[-1]), x, y, theta, angles, np.array(f[2:2 + n], dtype=float)))
    return scans


def test_intel_map_separates_hits_from_beams(shared_data: Path) -> None:
    scans = _intel_scans(shared_data / "intel" / "intel.gfs.log")
    assert len(scans) == 910
    grid = OccupancyGrid(OccupancyGridSettings(), (-30.0, -30.0, 30.0, 30.0))
    grid.integrate(scans)
    rng = np.random.default_rng(0)
    points, labels = [], []
    for s in scans[::10]:
        ok = s.ranges < 40
        a, d = s.theta + s.angles[ok], s.ranges[ok]
        u = rng.uniform(0, d - 0.1)
        points += [np.stack([s.x + d * np.cos(a), s.y + d * np.sin(a)], 1),
                   np.stack([s.x + u * np.cos(a), s.y + u * np.sin(a)], 1)]
        labels += [np.ones(ok.sum()), np.zeros(ok.sum())]
    p = grid.probability(np.concatenate(points))
    assert metrics.roc_auc(p, np.concatenate(labels)) > 0.9
