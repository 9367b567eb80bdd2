"""A tilted laser, deskew, the 2D slice of a PointCloud2."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from tests.ros.helpers import LS, MAX, PC, Msgs, moving_tf, read, static_tf, write_custom


def test_upside_down_laser_is_mirrored(tmp_path: Path) -> None:
    m = Msgs(False)
    flip = np.array([1.0, 0.0, 0.0, 0.0])  # roll = pi
    angles = np.array([-0.5, 0.0, 0.5])
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", -0.5, 0.5, np.array([2.0, 3.0, MAX]))),
             *moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
             static_tf(m, "base_link", "laser", (0.1, 0, 0.3), flip)]
    (scan,), _ = read(write_custom(tmp_path / "flip", items))
    assert scan.theta == pytest.approx(0.0) and scan.x == pytest.approx(0.1)
    np.testing.assert_allclose(scan.angles, -angles, atol=1e-7)
    np.testing.assert_allclose(scan.ranges, [2.0, 3.0, MAX], rtol=1e-6)


def test_deskew_puts_endpoints_where_they_were_measured(tmp_path: Path) -> None:
    """A robot driving at 2 m/s towards a wall at x = 10; beams 10 ms apart."""
    m = Msgs(False)
    v, dt, n = 2.0, 0.01, 21
    angles = np.linspace(-0.5, 0.5, n)
    beam_x = v * (1.0 + dt * np.arange(n))  # laser x when beam i is measured (scan stamped at t = 1)
    ranges = (10.0 - beam_x) / np.cos(angles)
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", -0.5, 0.05, ranges, time_inc=dt, range_max=50.0)),
             *moving_tf(m, np.array([0.0, 3.0]), np.array([0.0, 3.0 * v])),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "skew", items)
    (plain,), _ = read(path)
    (fixed,), _ = read(path, deskew=True)
    for scan, ok in ((plain, False), (fixed, True)):
        end_x = scan.x + scan.ranges * np.cos(scan.theta + scan.angles)
        assert np.allclose(end_x, 10.0, atol=1e-5) == ok
    assert fixed.x == pytest.approx(2.0) and plain.x == pytest.approx(2.0)
    assert np.abs(plain.x + plain.ranges * np.cos(plain.angles) - 10.0).max() > 0.3


def test_deskew_needs_a_pose_for_every_beam(tmp_path: Path) -> None:
    m = Msgs(False)
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, np.ones(11), time_inc=0.1)),
             ("/scan", LS, 1.5, m.laserscan(1.5, "laser", 0, 0.1, np.ones(11), time_inc=0.1)),
             *moving_tf(m, np.array([0.0, 2.2]), np.zeros(2)),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    got, stats = read(write_custom(tmp_path / "skew", items), deskew=True)
    assert [s.t for s in got] == [1.0] and stats.skipped == {"extrapolation": 1}


def test_pointcloud_height_band_in_a_chosen_frame(tmp_path: Path) -> None:
    m = Msgs(False)
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.05], [3.0, 0.0, 0.5], [0.0, -1.0, -0.45], [np.nan, 0, 0]])
    items = [("/points", PC, 1.0, m.cloud(1.0, "lidar", pts)),
             *moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
             static_tf(m, "base_link", "lidar", (0, 0, 0.5), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "cloud", items)
    (scan,), _ = read(path)  # band -0.1..0.1 in the lidar frame
    np.testing.assert_allclose(scan.angles, [0.0, math.pi / 2], atol=1e-7)
    np.testing.assert_allclose(scan.ranges, [1.0, 2.0], rtol=1e-6)
    (scan,), _ = read(path, cloud_frame="base_link", cloud_z_min=-0.1, cloud_z_max=0.1)  # lidar z -0.5 is base z 0
    np.testing.assert_allclose(scan.angles, [-math.pi / 2], atol=1e-7)
    np.testing.assert_allclose(scan.ranges, [1.0], rtol=1e-6)
    with pytest.raises(InputError, match=r"1 empty"):
        read(path, cloud_z_min=5.0, cloud_z_max=6.0)
