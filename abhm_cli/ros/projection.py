"""One scan onto the plane, where its laser is not a level one at one pose (formats/ros.md).

A tilted laser has its beams projected; ``deskew`` takes every beam from the pose at its own time;
a PointCloud2 becomes the 2D slice of its points in a height band. The common case (a level
LaserScan, no deskew) never comes here: scans.py builds it directly.
"""

from __future__ import annotations

import math

import numpy as np

from abhm_cli.config import RosSettings
from abhm_cli.ros.messages import ScanRecord
from abhm_cli.ros.plan import RosPlan
from abhm_cli.ros.stats import RosStats, Skip
from abhm_cli.ros.tf import normalize_frame, quat_rotate, yaw_of
from abhm_cli.scan import Scan, wrap_angle


def level(q: np.ndarray) -> bool:
    """Whether the rotation keeps the z axis vertical (1 - R[2, 2] is 0)."""
    return 2.0 * (q[0] * q[0] + q[1] * q[1]) < 1e-12


def make_scan(rec: ScanRecord, t: np.ndarray, q: np.ndarray, plan: RosPlan, settings: RosSettings,
              stats: RosStats) -> Scan | None:
    """The scan of ``rec`` with the laser at translation ``t``, rotation ``q`` in the fixed frame
    (index 0); None when it is skipped (counted in ``stats``)."""
    x, y, theta = float(t[0]), float(t[1]), float(yaw_of(q))
    if rec.points is not None:
        return _cloud_scan(rec, t, q, theta, plan, settings, stats)
    assert rec.angles is not None and rec.ranges is not None
    if rec.ranges.shape[0] == 0:
        stats.skip(Skip.EMPTY)
        return None
    angles, ranges = rec.angles, rec.ranges
    if settings.deskew and rec.time_increment > 0:
        deskewed = _deskew(rec, t, theta, plan, stats)
        if deskewed is None:
            return None
        angles, ranges = deskewed
    elif not level(q):
        angles, ranges = _tilted_beams(angles, ranges, q, theta, rec.max_range)
    return Scan(0, rec.stamp, x, y, theta, angles, ranges, rec.max_range, rec.source, rec.frame)


def _tilted_beams(angles: np.ndarray, ranges: np.ndarray, q: np.ndarray, theta: float,
                  max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Beams of a laser that is not level (e.g. mounted upside down), projected onto the plane."""
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    world = quat_rotate(np.broadcast_to(q, (angles.shape[0], 4)), dirs)
    planar = np.hypot(world[:, 0], world[:, 1])
    new_angles = np.arctan2(world[:, 1], world[:, 0]) - theta
    hit = np.isfinite(ranges) & (ranges < max_range)
    new_ranges = np.where(hit, ranges * planar, ranges)
    return wrap_angle(new_angles), new_ranges


def _deskew(rec: ScanRecord, t0: np.ndarray, theta0: float, plan: RosPlan,
            stats: RosStats) -> tuple[np.ndarray, np.ndarray] | None:
    """Re-project every beam, taken from the laser pose at its own time, into the pose at the first beam.

    Hits keep their true endpoint; the beam is then drawn from the first beam's origin (an error of
    at most the distance moved during one sweep). No-return beams keep their range and turn with
    the laser.
    """
    assert rec.angles is not None and rec.ranges is not None
    n = rec.ranges.shape[0]
    stamps = rec.stamp + rec.time_increment * np.arange(n)
    t, q, valid = plan.buffer.lookup(plan.fixed_frame, rec.frame, stamps)
    if not valid.all():
        stats.skip(Skip.EXTRAPOLATION)
        return None
    dirs = np.stack([np.cos(rec.angles), np.sin(rec.angles), np.zeros(n)], axis=1)
    world = quat_rotate(q, dirs)
    heading = np.arctan2(world[:, 1], world[:, 0])
    r = rec.ranges
    hit = np.isfinite(r) & (r < rec.max_range)
    planar = np.where(hit, r * np.hypot(world[:, 0], world[:, 1]), 0.0)
    ex = t[:, 0] + planar * np.cos(heading) - t0[0]
    ey = t[:, 1] + planar * np.sin(heading) - t0[1]
    c, s = math.cos(theta0), math.sin(theta0)
    lx, ly = c * ex + s * ey, -s * ex + c * ey
    angles = np.where(hit, np.arctan2(ly, lx), heading - theta0)
    ranges = np.where(hit, np.hypot(lx, ly), r)
    return wrap_angle(angles), ranges


def _cloud_scan(rec: ScanRecord, t: np.ndarray, q: np.ndarray, theta: float, plan: RosPlan, settings: RosSettings,
                stats: RosStats) -> Scan | None:
    """The 2D slice of a cloud: points in the height band, as angle/planar range about the sensor."""
    points = rec.points
    assert points is not None
    band_frame = normalize_frame(settings.cloud_frame) if settings.cloud_frame else rec.frame
    if band_frame == rec.frame:
        z = points[:, 2]
    else:
        bt, bq, bv = plan.buffer.lookup(band_frame, rec.frame, np.array([rec.stamp]))
        if not bv[0]:
            connected = plan.buffer.can_transform(band_frame, rec.frame)
            stats.skip(Skip.EXTRAPOLATION if connected else Skip.UNCONNECTED)
            return None
        z = quat_rotate(np.broadcast_to(bq[0], (points.shape[0], 4)), points)[:, 2] + bt[0, 2]
    points = points[(z >= settings.cloud_z_min) & (z <= settings.cloud_z_max)]
    if points.shape[0] == 0:
        stats.skip(Skip.EMPTY)
        return None
    if level(q):
        local = points[:, :2]
    else:  # express the points in the plane, about the sensor's projected pose
        world = quat_rotate(np.broadcast_to(q, (points.shape[0], 4)), points)
        c, s = math.cos(theta), math.sin(theta)
        local = np.stack([c * world[:, 0] + s * world[:, 1], -s * world[:, 0] + c * world[:, 1]], axis=1)
    angles = np.arctan2(local[:, 1], local[:, 0])
    ranges = np.hypot(local[:, 0], local[:, 1])
    order = np.argsort(angles, kind="stable")
    return Scan(0, rec.stamp, float(t[0]), float(t[1]), theta, angles[order], ranges[order], math.inf, rec.source,
                rec.frame)
