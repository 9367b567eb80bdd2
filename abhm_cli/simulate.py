"""Procedural worlds, a collision-free robot tour through them, and a vectorised 2-D lidar.

``simulate(settings)`` is seeded and fully deterministic. It

1. builds a world raster (the ground truth; abhm_cli/simulated_world.py): outer walls plus ``rooms``
   (a grid of rooms joined by doors along a random spanning tree, plus a few extra doors),
   ``corridors`` (horizontal corridors with side rooms, joined by one vertical corridor) or
   ``clutter`` (an open hall with random boxes and discs) or ``warehouse`` (rack rows, aisles and a
   loading floor, for large maps);
2. plans a tour (abhm_cli/simulated_tour.py): greedy nearest-unvisited place (room centres, corridor
   stops) by BFS on a coarse grid of cells whose points all keep ``ROBOT_CLEARANCE`` from obstacles,
   shortcut by line of sight, then sampled at ``scans`` poses evenly spaced along it, with smoothed
   headings;
3. moves ``moving_objects`` discs back and forth on straight free segments near the tour;
4. casts every beam through the raster (steps of resolution / 2 with the exact entry into the hit
   cell) and against the discs, then adds range noise, no-returns and dropouts.

Independent random streams (world, tour, discs, sensor) are spawned from the seed, so changing
e.g. the noise settings leaves the world and the path unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from abhm_cli.errors import UsageError
from abhm_cli.formats.ground_truth import GroundTruth
from abhm_cli.limits import require_memory
from abhm_cli.scan import Scan
from abhm_cli.simulated_tour import plan_tour, poses_along
from abhm_cli.simulated_world import World, build_world, clearance, lookup

WORLDS = ("rooms", "corridors", "clutter", "warehouse")
SCAN_PERIOD = 0.1                # seconds between scans (10 Hz)
ROBOT_RADIUS = 0.3               # moving discs keep this far (plus their radius) from the robot
DISC_RADIUS = (0.3, 0.5)
DISC_SPEED = (0.5, 1.5)          # m/s
DISC_TRAVEL = (3.0, 8.0)         # metres of straight segment (shortened to fit the free space)
DISC_TRIES = 200
MAX_CELLS = 25_000_000
MAX_MOVING_OBJECTS = 1000
_RAY_CHUNK = 8192
_BLOCK = 32                      # ray-marching samples evaluated per round


@dataclass
class SimulationSettings:
    world: str = "rooms"          # "rooms" (rooms joined by doors), "corridors", "clutter" (open hall, obstacles)
    width: float = 30.0           # metres
    height: float = 20.0
    resolution: float = 0.05      # ground-truth raster cell size
    scans: int = 300
    beams: int = 181              # over fov, inclusive of both ends
    fov_deg: float = 180.0
    max_range: float = 12.0       # sensor range; beyond -> no return, reported as range == max_range
    range_noise: float = 0.01     # std dev, metres
    dropout: float = 0.01         # probability a beam returns nothing (reported as NaN)
    moving_objects: int = 0       # like the paper's dynamic dataset: discs moving on straight lines
    seed: int = 0

    def validate(self, source: str = "simulate", streamed: bool = False) -> None:
        """``streamed``: for ``SimulationStream``, which never holds the scans (hook: tiles, issue 11)."""
        def bad(message: str) -> None:
            raise UsageError(source, message)

        if self.world not in WORLDS:
            bad(f"world must be one of {', '.join(WORLDS)}, not {self.world!r}")
        for name in ("width", "height", "resolution", "fov_deg", "max_range", "range_noise", "dropout"):
            if not math.isfinite(getattr(self, name)):
                bad(f"{name} must be a finite number, not {getattr(self, name)!r}")
        if not 0 <= self.seed <= 2**63 - 1:
            bad(f"seed must be in [0, 2**63 - 1], not {self.seed}")
        if self.moving_objects > MAX_MOVING_OBJECTS:
            bad(f"moving_objects must be at most {MAX_MOVING_OBJECTS}")
        if not 0 < self.resolution <= 0.1:   # coarser, doorways get too narrow for the robot
            bad("resolution must be in (0, 0.1] metres")
        if self.width < 3 or self.height < 3:
            bad("width and height must be at least 3 metres")
        if (self.width / self.resolution) * (self.height / self.resolution) > MAX_CELLS:
            bad(f"the raster would exceed {MAX_CELLS} cells: use a coarser resolution or a smaller world")
        if self.scans < 1 or self.beams < 1:
            bad("scans and beams must be at least 1")
        # simulate() holds the scans (ranges, angles: 16 bytes a beam, ray casting about 10x that); a
        # stream one bit a beam and 40 bytes a scan (dropouts, poses, times), plus a chunk in flight.
        need = self.scans * self.beams * 16 * 10 if not streamed else self.scans * (self.beams // 8 + 41)
        require_memory(need, f"simulating {self.scans} scans of {self.beams} beams", "use fewer --scans or --beams",
                       path=source)
        if not 0 < self.fov_deg <= 360:
            bad("fov_deg must be in (0, 360]")
        if not self.max_range > 0:
            bad("max_range must be positive")
        if self.range_noise < 0 or not 0 <= self.dropout <= 1:
            bad("range_noise must be >= 0 and dropout in [0, 1]")
        if self.moving_objects < 0:
            bad("moving_objects must be >= 0")


@dataclass(frozen=True)
class MovingDisc:
    """A disc going back and forth between ``start`` and ``end``; at ``t0`` it leaves ``start``."""

    start: tuple[float, float]
    end: tuple[float, float]
    radius: float
    speed: float
    t0: float

    def positions(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 2) centres at times ``t`` (a triangle wave along the segment)."""
        a, b = np.asarray(self.start), np.asarray(self.end)
        length = float(np.hypot(*(b - a)))
        t = np.asarray(t, dtype=np.float64)
        if length == 0:
            return np.broadcast_to(a, (t.size, 2)).copy()
        u = np.mod((t - self.t0) * self.speed, 2 * length)
        s = np.where(u <= length, u, 2 * length - u)
        return a + np.outer(s / length, b - a)


@dataclass
class Simulation:
    scans: list[Scan]             # Scan.index 0.., t in seconds (10 Hz), laser pose in world frame
    truth: GroundTruth            # static world (moving objects are NOT in the truth raster)
    moving: list[MovingDisc] = field(default_factory=list)


def simulate(settings: SimulationSettings) -> Simulation:
    """Build the world, drive the robot through it and return its scans and the ground truth."""
    settings.validate()
    stream = SimulationStream(settings)
    scans = list(stream)
    return Simulation(scans, stream.truth(), stream.discs)


class SimulationStream:
    """``simulate`` scan by scan, for logs larger than memory: iterate it for the scans (cast
    ``chunk`` scans at a time), then ``truth()`` gives the ground truth (its observed cells are
    complete once every scan was cast). Memory: the world rasters, the poses (24 bytes a scan) and
    one bit per beam (the dropouts, drawn up front to keep the random streams of ``simulate``), never
    the scans. The scans equal ``simulate``'s for the same settings, whatever ``chunk``.
    """

    def __init__(self, settings: SimulationSettings, chunk: int = 1024) -> None:
        settings.validate(streamed=True)
        self.settings = settings
        self.chunk = max(1, chunk)
        world_ss, path_ss, disc_ss, sensor_ss = np.random.SeedSequence(settings.seed).spawn(4)
        self.world = build_world(settings, np.random.default_rng(world_ss))
        res = self.world.resolution
        clear = clearance(self.world.occupied, res, cap=DISC_RADIUS[1] + 0.3)
        path_rng = np.random.default_rng(path_ss)
        tour = plan_tour(self.world, clear, settings.scans, path_rng)
        self.poses = poses_along(tour, settings.scans, path_rng)
        self.times = np.arange(settings.scans) * SCAN_PERIOD
        self.discs = _place_discs(settings, self.poses, self.times, clear, res, np.random.default_rng(disc_ss))
        del clear
        self.angles = np.deg2rad(np.linspace(-settings.fov_deg / 2, settings.fov_deg / 2, settings.beams))
        self._sensor = np.random.default_rng(sensor_ss)
        # simulate() drew every dropout before any noise: the same order here, the dropouts packed.
        self._dropped = [np.packbits(self._sensor.random((min(self.chunk, settings.scans - lo), settings.beams))
                                     < settings.dropout, axis=1)
                         for lo in range(0, settings.scans, self.chunk)]
        self.observed = np.zeros_like(self.world.occupied)
        self._cast = 0

    def __iter__(self) -> Iterator[Scan]:
        if self._cast:
            raise RuntimeError("a SimulationStream is iterated once")
        st = self.settings
        for k, lo in enumerate(range(0, st.scans, self.chunk)):
            hi = min(lo + self.chunk, st.scans)
            dropped = np.unpackbits(self._dropped[k], axis=1, count=st.beams).astype(bool)
            self._dropped[k] = np.zeros(0, np.uint8)
            noise = self._sensor.normal(0.0, 1.0, (hi - lo, st.beams)) * st.range_noise
            true_ranges = _cast_scans(self.world, self.poses[lo:hi], self.angles, self.times[lo:hi], self.discs,
                                      st.max_range, ~dropped, self.observed)
            ranges = _measure(true_ranges, noise, dropped, st.max_range)
            for i in range(lo, hi):
                p = self.poses[i]
                yield Scan(i, float(self.times[i]), float(p[0]), float(p[1]), float(p[2]), self.angles.copy(),
                           ranges[i - lo], max_range=st.max_range, source="simulated")
            self._cast = hi

    def truth(self) -> GroundTruth:
        if self._cast < self.settings.scans:
            raise RuntimeError("the ground truth is complete only after every scan was cast")
        return GroundTruth(self.world.occupied.copy(), self.observed, self.world.resolution, (0.0, 0.0),
                           self.settings.world, self.settings.seed, list(self.world.doors))


# ------------------------------------------------------------------------------ moving objects


def _place_discs(settings: SimulationSettings, poses: np.ndarray, times: np.ndarray, clear: np.ndarray,
                 res: float, rng: np.random.Generator) -> list[MovingDisc]:
    """Discs on free segments that cross the robot's view at some scan, never touching the robot.

    A disc that cannot be placed after DISC_TRIES attempts (a tiny or crowded world) is left out.
    """
    discs: list[MovingDisc] = []
    fov = math.radians(settings.fov_deg)
    reach = max(1.6, min(5.0, 0.8 * settings.max_range))
    for _ in range(settings.moving_objects):
        for _ in range(DISC_TRIES):
            disc = _try_disc(poses, times, clear, res, fov, reach, rng)
            if disc is not None:
                discs.append(disc)
                break
    return discs


def _try_disc(poses: np.ndarray, times: np.ndarray, clear: np.ndarray, res: float, fov: float,
              reach: float, rng: np.random.Generator) -> MovingDisc | None:
    k = int(rng.integers(len(poses)))
    bearing = poses[k, 2] + rng.uniform(-0.4, 0.4) * fov
    dist = rng.uniform(1.5, reach)
    centre = poses[k, :2] + dist * np.array([math.cos(bearing), math.sin(bearing)])
    radius, speed = rng.uniform(*DISC_RADIUS), rng.uniform(*DISC_SPEED)
    psi, travel = rng.uniform(0, math.pi), rng.uniform(*DISC_TRAVEL)
    u = np.array([math.cos(psi), math.sin(psi)])
    s = np.arange(-travel / 2, travel / 2 + 1e-9, 0.5 * res)
    ok = lookup(clear, res, centre + s[:, None] * u, outside=-1.0) >= radius + 0.05
    mid = int(np.argmin(np.abs(s)))
    if not ok[mid]:
        return None
    lo = mid
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = mid
    while hi < len(s) - 1 and ok[hi + 1]:
        hi += 1
    if s[hi] - s[lo] < 1.0:
        return None
    a, b = centre + s[lo] * u, centre + s[hi] * u
    disc = MovingDisc((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), float(radius), float(speed),
                      float(times[k] - (s[mid] - s[lo]) / speed))
    gap = np.hypot(*(disc.positions(times) - poses[:, :2]).T)
    return disc if gap.min() >= radius + ROBOT_RADIUS else None


# ------------------------------------------------------------------------------------- sensing


def _cast_scans(world: World, poses: np.ndarray, angles: np.ndarray, times: np.ndarray,
                discs: list[MovingDisc], max_range: float, observe: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(scans, beams) noiseless ranges, inf for no return within ``max_range``.

    Marks in ``observed`` the cells traversed (up to the hit or max range) and hit by the beams
    where ``observe`` is set (dropped-out beams observe nothing).
    """
    n_scans, n_beams = len(poses), len(angles)
    ang = (poses[:, 2:3] + angles[None, :]).ravel()
    ox = np.repeat(poses[:, 0], n_beams)
    oy = np.repeat(poses[:, 1], n_beams)
    t_disc = _disc_hits(poses, ang.reshape(n_scans, n_beams), times, discs).ravel()
    limit = np.minimum(t_disc, max_range)
    t_static = np.full(ang.size, np.inf)
    obs = observe.ravel()
    for lo in range(0, ang.size, _RAY_CHUNK):
        part = slice(lo, lo + _RAY_CHUNK)
        t_static[part] = _march(world.occupied, world.resolution, ox[part], oy[part], ang[part], limit[part],
                                obs[part], observed)
    t = np.minimum(t_static, t_disc)
    t[t > max_range] = np.inf
    return t.reshape(n_scans, n_beams)


def _disc_hits(poses: np.ndarray, ang: np.ndarray, times: np.ndarray, discs: list[MovingDisc]) -> np.ndarray:
    """(scans, beams) distance to the nearest moving disc along each beam, inf if none."""
    out = np.full(ang.shape, np.inf)
    if not discs:
        return out
    centres = np.stack([d.positions(times) for d in discs], axis=1)          # (S, D, 2)
    radii = np.array([d.radius for d in discs])
    oc = poses[:, None, :2] - centres                                          # (S, D, 2)
    c = np.einsum("sdk,sdk->sd", oc, oc) - radii**2                            # > 0: laser outside
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=-1)                       # (S, B, 2)
    b = np.einsum("sbk,sdk->sbd", dirs, oc)
    disc = b * b - c[:, None, :]
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    valid = (disc >= 0) & (c[:, None, :] > 0) & (t > 0)
    return np.where(valid, t, np.inf).min(axis=2)


def _march(occ: np.ndarray, res: float, ox: np.ndarray, oy: np.ndarray, ang: np.ndarray, limit: np.ndarray,
           observe: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Distance to the first occupied cell along each ray (inf if none by ``limit``).

    Samples every res / 2 (walls are >= 1 cell thick, so none is jumped); the distance returned is
    the exact entry into the first occupied cell sampled.
    """
    h, w = occ.shape
    flat, seen_flat = occ.ravel(), observed.reshape(-1)
    step = 0.5 * res
    dx, dy = np.cos(ang), np.sin(ang)
    out = np.full(ang.size, np.inf)
    active = np.arange(ang.size)
    k0 = 1
    while active.size:
        t = np.arange(k0, k0 + _BLOCK) * step
        fx = (ox[active, None] + dx[active, None] * t) / res
        fy = (oy[active, None] + dy[active, None] * t) / res
        inside = (fx >= 0) & (fx < w) & (fy >= 0) & (fy < h)
        idx = np.clip(fy, 0, h - 1).astype(np.int64) * w + np.clip(fx, 0, w - 1).astype(np.int64)
        lim = limit[active, None]
        blocked = (~inside | flat[idx]) & (t <= lim + step)
        any_hit = blocked.any(axis=1)
        first = np.where(any_hit, blocked.argmax(axis=1), _BLOCK)
        free_run = (np.arange(_BLOCK) < first[:, None]) & (t < lim) & observe[active, None]
        seen_flat[idx[free_run]] = True
        rays = np.flatnonzero(any_hit)
        if rays.size:
            cell = idx[rays, first[rays]]
            tk = t[first[rays]]
            entry = _entry(ox[active[rays]], oy[active[rays]], dx[active[rays]], dy[active[rays]], cell, w, res)
            entry = np.clip(entry, tk - step, tk)
            real = (entry <= limit[active[rays]]) & inside[rays, first[rays]]
            out[active[rays[real]]] = entry[real]
            seen_flat[cell[real & observe[active[rays]]]] = True
        done = any_hit | (t[-1] > limit[active])
        active = active[~done]
        k0 += _BLOCK
    return out


def _entry(ox: np.ndarray, oy: np.ndarray, dx: np.ndarray, dy: np.ndarray, cell: np.ndarray, w: int,
           res: float) -> np.ndarray:
    """Ray parameter at which each ray enters the square of its cell (slab method)."""
    row, col = np.divmod(cell, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (col * res - ox) / dx, np.where(dx < 0, ((col + 1) * res - ox) / dx, -np.inf))
        ty = np.where(dy > 0, (row * res - oy) / dy, np.where(dy < 0, ((row + 1) * res - oy) / dy, -np.inf))
    return np.maximum(tx, ty)


def _measure(true_ranges: np.ndarray, noise: np.ndarray, dropped: np.ndarray, max_range: float) -> np.ndarray:
    """Noisy ranges: no return (and noise pushing past the range) -> max_range, dropout -> NaN."""
    ranges = np.maximum(true_ranges + noise, 0.0)
    ranges[~np.isfinite(true_ranges) | (ranges >= max_range)] = max_range
    ranges[dropped] = np.nan
    return ranges
