from __future__ import annotations

import math

import numpy as np
import pytest

from abhm_cli.config import SampleSettings
from abhm_cli.samples import SampleStats, build_samples, count_free, evaluation_points, holdout_blocks
from abhm_cli.scan import Scan


def scan(ranges, index=0, x=0.0, y=0.0, theta=0.0, max_range=math.inf):
    ranges = np.asarray(ranges, dtype=float)
    angles = np.linspace(-math.pi / 2, math.pi / 2, ranges.shape[0])
    return Scan(index, float(index), x, y, theta, angles, ranges, max_range, "test")


def test_endpoints_are_occupied_and_free_points_lie_before_the_hit() -> None:
    s = scan([2.0, 3.0, 4.0], x=1.0, y=-1.0, theta=0.3)
    settings = SampleSettings(max_range=10, free_per_metre=5, hit_margin=0.2)
    samples = build_samples([s], settings)
    points = samples.materialise(seed=0)
    occ = points.select(points.occupied == 1)
    angles = s.angles + s.theta
    expected = np.stack([1.0 + s.ranges * np.cos(angles), -1.0 + s.ranges * np.sin(angles)], axis=1)
    np.testing.assert_allclose(occ.xy, expected, atol=1e-5)  # float32 beam geometry: micrometres
    free = points.select(points.occupied == 0)
    d = np.hypot(free.x - 1.0, free.y + 1.0)
    assert len(free) == round(1.8 * 5) + round(2.8 * 5) + round(3.8 * 5)
    # every free point is on one of the beams, before its hit minus the margin
    beam_of = np.argmin(np.abs(np.angle(np.exp(1j * (np.arctan2(free.y + 1, free.x - 1)[:, None] - angles[None])))), axis=1)
    assert np.all(d <= s.ranges[beam_of] - 0.2 + 1e-9)


def test_invalid_ranges_are_dropped_and_counted() -> None:
    s = scan([np.nan, np.inf, 0.0, -1.0, 2.0, 50.0])
    stats = SampleStats()
    samples = build_samples([s], SampleSettings(max_range=40, no_return_free_cap=5, free_per_metre=1), stats)
    count_free(samples, stats)
    points = samples.materialise(0)
    assert (stats.beams_dropped_nan, stats.beams_dropped_inf, stats.beams_dropped_nonpositive) == (1, 1, 2)
    assert stats.beams_read == 6 and stats.beams_used == 2 and stats.beams_no_return == 1
    assert int(points.occupied.sum()) == 1
    # the no-return beam gives free points up to the cap only
    free = points.select(points.occupied == 0)
    assert np.hypot(free.x, free.y).max() <= 5.0
    assert stats.occupied_points + stats.free_points == len(points)


def test_sensor_max_range_is_a_no_return() -> None:
    s = scan([2.0, 12.0], max_range=12.0)
    samples = build_samples([s], SampleSettings(max_range=40))
    assert samples.occupied == 1 and len(samples.free) == 2


def test_scan_with_no_valid_beams_is_counted() -> None:
    stats = SampleStats()
    build_samples([scan([np.nan, 0.0]), scan([1.0], index=1)], SampleSettings(), stats)
    assert stats.scans_read == 2 and stats.scans_used == 1 and stats.scans_without_valid_beams == 1


def test_seeded() -> None:
    scans = [scan(np.full(30, 3.0), index=i, x=i * 0.1) for i in range(5)]
    samples = build_samples(scans, SampleSettings())
    a, b, c = samples.materialise(1), samples.materialise(1), samples.materialise(2)
    np.testing.assert_array_equal(a.xy, b.xy)
    assert not np.array_equal(a.xy, c.xy)


def test_evaluation_points_follow_the_ramos_ott_rule() -> None:
    s = scan([5.0, 39.0, 45.0, 1.0])
    pts = evaluation_points([s], seed=0)
    assert int(pts.occupied.sum()) == 3
    free = pts.select(pts.occupied == 0)
    assert len(free) == int(5 / 2) + int(39 / 2) + max(1, int(1 / 2))
    assert np.hypot(free.x, free.y).max() <= 39.0 - 0.1


def test_evaluation_points_leave_out_no_returns_of_a_short_range_sensor() -> None:
    # a 12 m sensor reports no return as 12.0: not an obstacle, so neither endpoint nor free points
    s = scan([5.0, 12.0, 13.0, 1.0], max_range=12.0)
    pts = evaluation_points([s], seed=0)
    assert int(pts.occupied.sum()) == 2
    hits = pts.select(pts.occupied == 1)
    np.testing.assert_allclose(np.sort(np.hypot(hits.x, hits.y)), [1.0, 5.0], rtol=1e-9)
    assert len(pts) == 2 + int(5 / 2) + max(1, int(1 / 2))


@pytest.mark.parametrize("n,fraction,length", [(910, 0.1, 40), (100, 0.2, 10), (50, 0.1, 40)])
def test_holdout_blocks(n: int, fraction: float, length: int) -> None:
    held = holdout_blocks(np.arange(n), fraction, length, seed=0)
    assert held.size > 0 and held.size < n
    starts = held[np.r_[True, np.diff(held) != 1]]
    assert np.all(starts % length == 0)
    assert abs(held.size - fraction * n) <= length
    np.testing.assert_array_equal(held, holdout_blocks(np.arange(n), fraction, length, seed=0))


def test_free_segments_stand_for_their_points() -> None:
    s = scan([2.0, 3.0, 50.0], x=1.0, theta=0.5)
    samples = build_samples([s], SampleSettings(max_range=40, free_per_metre=2, hit_margin=0.1, no_return_free_cap=4))
    free = samples.free
    np.testing.assert_allclose(free.length, [1.9, 2.9, 4.0], rtol=1e-6)
    np.testing.assert_array_equal(free.count, [4, 6, 8])
    assert len(samples) == 2 + 18 and samples.occupied_fraction == pytest.approx(2 / 20)
    angles = s.angles + s.theta
    np.testing.assert_allclose(free.dx, np.cos(angles), rtol=1e-6)
    np.testing.assert_allclose(free.far_ends()[2], [1.0 + 4 * np.cos(angles[2]), 4 * np.sin(angles[2])], rtol=1e-5)
    kept = samples.without_scans(np.array([0]))
    assert len(kept) == 0


def test_shared_angle_arrays_give_the_same_directions() -> None:
    angles = np.linspace(-1, 1, 7)
    a = Scan(0, 0.0, 0.0, 0.0, 0.3, angles, np.full(7, 2.0))
    b = Scan(1, 0.1, 0.0, 0.0, -0.4, angles, np.full(7, 2.0))  # same array object, another heading
    samples = build_samples([a, b], SampleSettings())
    hits = samples.points.xy
    np.testing.assert_allclose(hits[:7], np.stack([2 * np.cos(angles + 0.3), 2 * np.sin(angles + 0.3)], 1), atol=1e-5)
    np.testing.assert_allclose(hits[7:], np.stack([2 * np.cos(angles - 0.4), 2 * np.sin(angles - 0.4)], 1), atol=1e-5)
