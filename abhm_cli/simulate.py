"""Procedural worlds, a collision-free robot tour through them, and a vectorised 2-D lidar.

``simulate(settings)`` is seeded and fully deterministic. It

1. builds a world raster (the ground truth): outer walls plus ``rooms`` (a grid of rooms joined
   by doors along a random spanning tree, plus a few extra doors), ``corridors`` (horizontal
   corridors with side rooms, joined by one vertical corridor) or ``clutter`` (an open hall with
   random boxes and discs);
2. plans a tour: greedy nearest-unvisited place (room centres, corridor stops) by BFS on a coarse
   grid of cells whose points all keep ``ROBOT_CLEARANCE`` from obstacles, shortcut by line of sight,
   then sampled at ``scans`` poses evenly spaced along it, with smoothed headings;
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
from abhm_cli.formats.ground_truth import Door, GroundTruth
from abhm_cli.limits import require_memory
from abhm_cli.scan import Scan, wrap_angle

WORLDS = ("rooms", "corridors", "clutter", "warehouse")
SCAN_PERIOD = 0.1                # seconds between scans (10 Hz)
ROBOT_CLEARANCE = 0.22           # metres; 0.2 promised (a 0.4 m robot), the rest absorbs the sampling of segments
ROBOT_RADIUS = 0.3               # moving discs keep this far (plus their radius) from the robot
MAX_STEP = 0.4                   # metres of tour per scan: the tour stops growing at scans * MAX_STEP
PLAN_CELL = 0.1                  # metres, nominal cell of the planning grid
HEADING_SMOOTHING = 1.5          # metres of path either side averaged into the heading
OUTER_WALL = 0.3
WALL_THICKNESS = (0.15, 0.3)
DOOR_WIDTH = (0.7, 1.0)          # metres, before the opening is snapped to whole cells (never below 0.7)
DOOR_MARGIN = 0.35               # doors keep this far from room corners
ROOM_SIZE = 5.0                  # nominal room size (rooms world)
SIDE_ROOM_WIDTH = 4.5            # nominal side-room width along a corridor
BAND_HEIGHT = 9.0                # corridors world: one horizontal corridor per band this tall
EXTRA_DOORS = 0.2                # rooms world: chance of a door on a wall outside the spanning tree
OBSTACLE_GAP = 1.4               # clutter world: free space kept between obstacles
DISC_RADIUS = (0.3, 0.5)
DISC_SPEED = (0.5, 1.5)          # m/s
DISC_TRAVEL = (3.0, 8.0)         # metres of straight segment (shortened to fit the free space)
DISC_TRIES = 200
RACK_DEPTH = 1.2                 # warehouse: a double-sided rack row
AISLE_WIDTH = (2.6, 3.4)         # warehouse: between rack rows
RACK_RUN = (16.0, 28.0)          # warehouse: metres of rack between cross aisles
CROSS_AISLE = 4.0
DOCK_DEPTH = 8.0                 # warehouse: open loading floor along the bottom wall, with pallets
PLACE_STEP = 6.0                 # warehouse: tour stops along each aisle
MIN_PLACES = 4                   # tour targets: random free spots are added up to this many
MAX_CELLS = 25_000_000
MAX_MOVING_OBJECTS = 1000
_EPS = 1e-9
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


@dataclass
class World:
    """A generated world before any sensing: the static raster and the places a tour visits."""

    occupied: np.ndarray          # (H, W) bool, origin (0, 0), row 0 = lowest y
    resolution: float
    places: list[tuple[float, float]]   # points the tour should visit
    doors: list[Door] = field(default_factory=list)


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
        clear = _clearance(self.world.occupied, res, cap=DISC_RADIUS[1] + 0.3)
        path_rng = np.random.default_rng(path_ss)
        tour = _plan_tour(self.world, clear, settings.scans, path_rng)
        self.poses = _poses_along(tour, settings.scans, path_rng)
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


# ---------------------------------------------------------------------------------------- worlds


def build_world(settings: SimulationSettings, rng: np.random.Generator) -> World:
    """The static world of ``settings.world`` (``simulate`` seeds ``rng`` from its world stream)."""
    builders = {"rooms": _rooms_world, "corridors": _corridors_world, "clutter": _clutter_world,
                "warehouse": _warehouse_world}
    return builders[settings.world](settings, rng)


def _solid(settings: SimulationSettings) -> np.ndarray:
    shape = (max(1, round(settings.height / settings.resolution)), max(1, round(settings.width / settings.resolution)))
    return np.ones(shape, dtype=bool)


def _span(lo: float, hi: float, res: float, n: int, cover: bool) -> slice:
    """Cells touched by [lo, hi] (``cover``) or lying entirely inside it."""
    if cover:
        a, b = math.floor(lo / res + _EPS), math.ceil(hi / res - _EPS)
    else:
        a, b = math.ceil(lo / res - _EPS), math.floor(hi / res + _EPS)
    return slice(min(max(a, 0), n), min(max(b, 0), n))


def _paint(grid: np.ndarray, res: float, rect: tuple[float, float, float, float], value: bool, cover: bool) -> None:
    x0, y0, x1, y1 = rect
    grid[_span(y0, y1, res, grid.shape[0], cover), _span(x0, x1, res, grid.shape[1], cover)] = value


def _carve(grid: np.ndarray, res: float, rect: tuple[float, float, float, float]) -> None:
    # Only cells entirely inside become free: the wall between two carved areas keeps >= 1 cell.
    _paint(grid, res, rect, False, cover=False)


def _split(lo: float, hi: float, target: float, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Split [lo, hi] into about (hi - lo) / target rooms separated by walls of random thickness."""
    n = max(1, round((hi - lo) / target))
    cell = (hi - lo) / n
    centres = lo + cell * np.arange(1, n) + rng.uniform(-0.15, 0.15, n - 1) * cell
    halves = rng.uniform(*WALL_THICKNESS, n - 1) / 2
    starts = np.concatenate([[lo], centres + halves])
    ends = np.concatenate([centres - halves, [hi]])
    return list(zip(starts.tolist(), ends.tolist()))


def _door(grid: np.ndarray, res: float, wall: tuple[float, float], along: tuple[float, float],
          wall_is_vertical: bool, rng: np.random.Generator) -> Door:
    """Carve a doorway through ``wall`` (its extent across) somewhere within ``along``; returns it.

    The opening's edges lie on cell edges, so the free gap is exactly the recorded width (a whole
    number of cells, at least DOOR_WIDTH[0])."""
    width = rng.uniform(*DOOR_WIDTH)
    lo, hi = along[0] + DOOR_MARGIN + width / 2, along[1] - DOOR_MARGIN - width / 2
    centre = rng.uniform(lo, hi) if hi > lo else (along[0] + along[1]) / 2
    cells = max(math.ceil(DOOR_WIDTH[0] / res - _EPS), round(width / res))
    start = round((centre - width / 2) / res) * res
    a, b = start, start + cells * res
    across = (wall[0] - 0.5, wall[1] + 0.5)    # reaches into the free space on both sides
    middle = (wall[0] + wall[1]) / 2
    if wall_is_vertical:
        _carve(grid, res, (across[0], a, across[1], b))
        return Door((middle, (a + b) / 2), (1.0, 0.0), b - a, wall[1] - wall[0])
    _carve(grid, res, (a, across[0], b, across[1]))
    return Door(((a + b) / 2, middle), (0.0, 1.0), b - a, wall[1] - wall[0])


def _door_edges(nx: int, ny: int, rng: np.random.Generator) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """A random spanning tree of the nx x ny room grid (all rooms connected) plus extra edges."""
    edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)]
    edges += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def root(a: tuple[int, int]) -> tuple[int, int]:
        while parent.get(a, a) != a:
            a = parent[a]
        return a

    chosen = []
    for k in rng.permutation(len(edges)):
        a, b = edges[k]
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[ra] = rb
            chosen.append(edges[k])
        elif rng.random() < EXTRA_DOORS:
            chosen.append(edges[k])
    return chosen


def _rooms_world(settings: SimulationSettings, rng: np.random.Generator) -> World:
    grid, res = _solid(settings), settings.resolution
    xs = _split(OUTER_WALL, settings.width - OUTER_WALL, ROOM_SIZE, rng)
    ys = _split(OUTER_WALL, settings.height - OUTER_WALL, ROOM_SIZE, rng)
    for x0, x1 in xs:
        for y0, y1 in ys:
            _carve(grid, res, (x0, y0, x1, y1))
    doors = []
    for (i, j), (k, l) in _door_edges(len(xs), len(ys), rng):
        if k > i:   # wall between columns i and k, door along room row j
            doors.append(_door(grid, res, (xs[i][1], xs[k][0]), ys[j], True, rng))
        else:
            doors.append(_door(grid, res, (ys[j][1], ys[l][0]), xs[i], False, rng))
    places = [((x0 + x1) / 2, (y0 + y1) / 2) for x0, x1 in xs for y0, y1 in ys]
    return World(grid, res, places, doors)


def _corridors_world(settings: SimulationSettings, rng: np.random.Generator) -> World:
    grid, res = _solid(settings), settings.resolution
    w, h = settings.width, settings.height
    half = rng.uniform(1.8, 2.4) / 2           # corridor half-width
    t = rng.uniform(*WALL_THICKNESS)
    vx = float(np.clip(rng.uniform(0.3, 0.7) * w, OUTER_WALL + half, w - OUTER_WALL - half))
    _carve(grid, res, (vx - half, OUTER_WALL, vx + half, h - OUTER_WALL))
    places = [(vx, y) for y in np.arange(OUTER_WALL + 2.0, h - OUTER_WALL, 4.0)]
    n_bands = max(1, round((h - 2 * OUTER_WALL) / BAND_HEIGHT))
    edges = np.linspace(OUTER_WALL, h - OUTER_WALL, n_bands + 1)
    segments = [(OUTER_WALL, vx - half - t), (vx + half + t, w - OUTER_WALL)]
    doors = []
    for k in range(n_bands):
        lo = edges[k] + (t / 2 if k > 0 else 0.0)
        hi = edges[k + 1] - (t / 2 if k < n_bands - 1 else 0.0)
        yc = (lo + hi) / 2 + rng.uniform(-0.5, 0.5)
        _carve(grid, res, (OUTER_WALL, yc - half, w - OUTER_WALL, yc + half))
        places += [(x, yc) for x in np.arange(OUTER_WALL + 2.0, w - OUTER_WALL, 4.0)]
        sides = [((lo, yc - half - t), (yc - half - t, yc - half)), ((yc + half + t, hi), (yc + half, yc + half + t))]
        for (y0, y1), wall in sides:
            if y1 - y0 < 2.0:
                continue
            for x_lo, x_hi in segments:
                if x_hi - x_lo < 2.5:
                    continue
                for x0, x1 in _split(x_lo, x_hi, SIDE_ROOM_WIDTH, rng):
                    _carve(grid, res, (x0, y0, x1, y1))
                    doors.append(_door(grid, res, wall, (x0, x1), False, rng))
                    places.append(((x0 + x1) / 2, (y0 + y1) / 2))
    return World(grid, res, [(float(x), float(y)) for x, y in places], doors)


def _clutter_world(settings: SimulationSettings, rng: np.random.Generator) -> World:
    grid, res = _solid(settings), settings.resolution
    w, h = settings.width, settings.height
    _carve(grid, res, (OUTER_WALL, OUTER_WALL, w - OUTER_WALL, h - OUTER_WALL))
    area = (w - 2 * OUTER_WALL) * (h - 2 * OUTER_WALL)
    wanted = int(area / 10)
    placed = np.zeros((wanted, 3))                     # (x, y, bounding radius)
    count = 0
    for _ in range(20 * wanted):
        if count >= wanted:
            break
        box = rng.random() < 0.6
        size = (rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.6), rng.uniform(0, math.pi)) if box else (rng.uniform(0.15, 0.5),)
        bound = math.hypot(size[0], size[1]) if box else size[0]
        margin = OUTER_WALL + OBSTACLE_GAP + bound
        if w - 2 * margin <= 0 or h - 2 * margin <= 0:
            continue
        cx, cy = rng.uniform(margin, w - margin), rng.uniform(margin, h - margin)
        near = placed[:count]
        if (np.hypot(near[:, 0] - cx, near[:, 1] - cy) < near[:, 2] + bound + OBSTACLE_GAP).any():
            continue
        _stamp(grid, res, cx, cy, size)
        placed[count] = (cx, cy, bound)
        count += 1
    step = 4.0
    places = [(float(x), float(y)) for x in np.arange(OUTER_WALL + 2.0, w - OUTER_WALL, step)
              for y in np.arange(OUTER_WALL + 2.0, h - OUTER_WALL, step)]
    return World(grid, res, places)


def _warehouse_world(settings: SimulationSettings, rng: np.random.Generator) -> World:
    """A hall of rack rows along x separated by aisles, cut by cross aisles shared by every row, and
    an open loading floor with pallets along the bottom wall (sized for 200 m x 200 m and more)."""
    grid, res = _solid(settings), settings.resolution
    w, h = settings.width, settings.height
    _carve(grid, res, (OUTER_WALL, OUTER_WALL, w - OUTER_WALL, h - OUTER_WALL))
    dock = min(DOCK_DEPTH, 0.25 * (h - 2 * OUTER_WALL))
    runs: list[tuple[float, float]] = []            # rack spans along x, the same in every row
    x = OUTER_WALL + CROSS_AISLE
    while x + 2.0 <= w - OUTER_WALL - CROSS_AISLE:
        length = min(rng.uniform(*RACK_RUN), w - OUTER_WALL - CROSS_AISLE - x)
        runs.append((x, x + length))
        x += length + CROSS_AISLE
    places: list[tuple[float, float]] = []
    y = OUTER_WALL + dock
    aisles = []
    while True:
        aisle = rng.uniform(*AISLE_WIDTH)
        if y + aisle + RACK_DEPTH + AISLE_WIDTH[0] > h - OUTER_WALL:
            break
        aisles.append(y + aisle / 2)
        y += aisle
        for x0, x1 in runs:
            _paint(grid, res, (x0, y, x1, y + RACK_DEPTH), True, cover=True)
        y += RACK_DEPTH
    aisles.append((y + h - OUTER_WALL) / 2)
    for k, yc in enumerate(aisles):
        xs = np.arange(OUTER_WALL + 2.0, w - OUTER_WALL - 1.0, PLACE_STEP)
        places += [(float(x), float(yc)) for x in (xs if k % 2 == 0 else xs[::-1])]
    for _ in range(int((w - 2 * OUTER_WALL) * dock / 25)):  # pallets: one per 25 m^2 of loading floor
        cx = rng.uniform(OUTER_WALL + 1.5, w - OUTER_WALL - 1.5)
        cy = rng.uniform(OUTER_WALL + 1.5, OUTER_WALL + max(dock - 1.5, 1.6))
        _stamp(grid, res, cx, cy, (rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6), rng.uniform(0, math.pi)))
    places += [(float(x), OUTER_WALL + dock / 2) for x in np.arange(OUTER_WALL + 2.0, w - OUTER_WALL, 2 * PLACE_STEP)]
    return World(grid, res, places)


def _stamp(grid: np.ndarray, res: float, cx: float, cy: float, size: tuple[float, ...]) -> None:
    """Mark a disc (radius,) or a rotated box (half x, half y, angle) centred at (cx, cy)."""
    bound = math.hypot(size[0], size[1]) if len(size) == 3 else size[0]
    rows = _span(cy - bound, cy + bound, res, grid.shape[0], cover=True)
    cols = _span(cx - bound, cx + bound, res, grid.shape[1], cover=True)
    yy, xx = np.mgrid[rows, cols]
    dx, dy = (xx + 0.5) * res - cx, (yy + 0.5) * res - cy
    if len(size) == 3:
        c, s = math.cos(size[2]), math.sin(size[2])
        inside = (np.abs(c * dx + s * dy) <= size[0]) & (np.abs(-s * dx + c * dy) <= size[1])
    else:
        inside = dx * dx + dy * dy <= size[0] ** 2
    grid[rows, cols] |= inside
    grid[int(cy / res), int(cx / res)] = True      # never thinner than one cell


# ------------------------------------------------------------------------------------ clearance


def _clearance(occ: np.ndarray, res: float, cap: float) -> np.ndarray:
    """Per cell, a lower bound (metres) on the distance from ANY point of it to any occupied cell.

    Exact Euclidean distance between cell centres (separable transform, exact up to ``cap``;
    farther values are under-estimated), minus res * sqrt(2) for the two half-cell diagonals.
    """
    h, w = occ.shape
    kcap = int(math.ceil(cap / res)) + 2
    rows = np.arange(h)[:, None]
    big = h + kcap + 1
    above = np.maximum.accumulate(np.where(occ, rows, -big), axis=0)
    below = np.minimum.accumulate(np.where(occ, rows, 2 * big)[::-1], axis=0)[::-1]
    g = np.minimum(np.minimum(rows - above, below - rows), kcap).astype(np.float32)
    g2 = g * g
    d2 = g2.copy()
    for k in range(1, min(kcap, w - 1) + 1):
        np.minimum(d2[:, k:], g2[:, :-k] + k * k, out=d2[:, k:])
        np.minimum(d2[:, :-k], g2[:, k:] + k * k, out=d2[:, :-k])
    return np.sqrt(d2, dtype=np.float64) * res - res * math.sqrt(2)


def _lookup(grid: np.ndarray, res: float, pts: np.ndarray, outside: bool) -> np.ndarray:
    """Values of ``grid`` at the cells containing ``pts`` (N, 2); ``outside`` beyond the raster."""
    fc, fr = np.floor(pts[:, 0] / res), np.floor(pts[:, 1] / res)
    inside = (fc >= 0) & (fc < grid.shape[1]) & (fr >= 0) & (fr < grid.shape[0])
    vals = grid[np.where(inside, fr, 0).astype(np.int64), np.where(inside, fc, 0).astype(np.int64)]
    return np.where(inside, vals, outside)


# ----------------------------------------------------------------------------------------- tour


def _plan_tour(world: World, clear: np.ndarray, n_scans: int, rng: np.random.Generator) -> np.ndarray:
    """A collision-free polyline (P, 2) visiting the world's places, nearest unvisited first."""
    res = world.resolution
    safe = clear >= ROBOT_CLEARANCE
    f = max(1, round(PLAN_CELL / res))
    hc, wc = safe.shape[0] // f, safe.shape[1] // f
    # A node is free only if every fine cell in it is safe: then so is every segment between
    # 8-neighbouring free nodes (it lies in the closure of the two nodes).
    nodes = safe[: hc * f, : wc * f].reshape(hc, f, wc, f).all(axis=(1, 3))
    if not nodes.any():
        raise UsageError("simulate", f"no free space {ROBOT_CLEARANCE} m from obstacles: make the world larger")
    cell = f * res
    targets = _snap_places(world.places, nodes, cell)
    free = np.argwhere(nodes)
    while len(targets) < min(MIN_PLACES, len(free)):      # e.g. a world of one room
        r, c = free[rng.integers(len(free))]
        if (int(r), int(c)) not in targets:
            targets.append((int(r), int(c)))
    current = targets[rng.integers(len(targets))]
    remaining = np.zeros_like(nodes)
    for r, c in targets:
        remaining[r, c] = True
    remaining[current] = False
    legs, length, budget = [_centres([current], cell)], 0.0, n_scans * MAX_STEP
    while remaining.any() and length < budget:
        dist, goal = _bfs(nodes, current, remaining)
        if goal is None:
            break
        leg = _backtrack(dist, goal)
        for r, c in leg:
            remaining[r, c] = False
        # Shortcut each leg on its own: across legs it would skip the excursions into rooms.
        legs.append(_shortcut(_centres(leg, cell), safe, res)[1:])
        length += float(np.hypot(*np.diff(np.vstack([legs[-2][-1:], legs[-1]]), axis=0).T).sum())
        current = goal
    return _truncate(np.vstack(legs), budget)


def _truncate(line: np.ndarray, length: float) -> np.ndarray:
    """The first ``length`` metres of a polyline (the last leg may overshoot the budget)."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= length:
        return line
    k = int(np.searchsorted(cum, length))              # cum[k-1] < length <= cum[k]
    f = (length - cum[k - 1]) / seg[k - 1]
    return np.vstack([line[:k], line[k - 1] + f * (line[k] - line[k - 1])])


def _centres(nodes: list[tuple[int, int]], cell: float) -> np.ndarray:
    """(row, col) planning nodes -> (x, y) of their centres."""
    return (np.array(nodes, dtype=np.float64)[:, ::-1] + 0.5) * cell


def _snap_places(places: list[tuple[float, float]], nodes: np.ndarray, cell: float,
                 reach: float = 2.0) -> list[tuple[int, int]]:
    """Each place moved to the nearest free node within ``reach`` metres; unique, in order."""
    k = int(math.ceil(reach / cell))
    out: list[tuple[int, int]] = []
    for x, y in places:
        r0, c0 = int(y // cell), int(x // cell)
        rs = slice(max(r0 - k, 0), max(min(r0 + k + 1, nodes.shape[0]), 0))
        cs = slice(max(c0 - k, 0), max(min(c0 + k + 1, nodes.shape[1]), 0))
        free = np.argwhere(nodes[rs, cs]) + np.array([rs.start, cs.start])
        if not free.size:
            continue
        d = np.hypot((free[:, 1] + 0.5) * cell - x, (free[:, 0] + 0.5) * cell - y)
        best = int(np.argmin(d))
        node = (int(free[best, 0]), int(free[best, 1]))
        if d[best] <= reach and node not in out:
            out.append(node)
    return out


def _bfs(free: np.ndarray, start: tuple[int, int], targets: np.ndarray) -> tuple[np.ndarray, tuple[int, int] | None]:
    """8-connected breadth-first search from ``start``; stops at the first ring reaching a target.

    Works on flat indices of a grid padded with a blocked border, so each ring costs its own size.
    Returns the (H, W) ring numbers (-1 where not reached) and the target found (None if none).
    """
    h, w = free.shape
    pw = w + 2
    open_ = np.pad(free, 1, constant_values=False).ravel()
    wanted = np.pad(targets, 1, constant_values=False).ravel()
    offsets = np.array([-pw - 1, -pw, -pw + 1, -1, 1, pw - 1, pw, pw + 1])
    dist = np.full(open_.size, -1, dtype=np.int32)
    frontier = np.array([(start[0] + 1) * pw + start[1] + 1])
    dist[frontier] = 0
    goal: tuple[int, int] | None = None
    d = 0
    while frontier.size:
        hits = frontier[wanted[frontier]]
        if hits.size:
            r, c = divmod(int(hits.min()), pw)       # the first in row-major order
            goal = (r - 1, c - 1)
            break
        ring = (frontier[:, None] + offsets).ravel()
        ring = np.unique(ring[open_[ring] & (dist[ring] < 0)])
        d += 1
        dist[ring] = d
        frontier = ring
    return dist.reshape(h + 2, pw)[1:-1, 1:-1], goal


_NEIGHBOURS = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]


def _backtrack(dist: np.ndarray, goal: tuple[int, int]) -> list[tuple[int, int]]:
    """Nodes from the BFS start to ``goal``, preferring to keep the direction of the last step."""
    h, w = dist.shape
    r, c = goal
    path, last = [goal], (0, 0)
    for d in range(int(dist[goal]) - 1, -1, -1):
        for dr, dc in [last] + _NEIGHBOURS:
            rr, cc = r + dr, c + dc
            if (dr, dc) != (0, 0) and 0 <= rr < h and 0 <= cc < w and dist[rr, cc] == d:
                break
        r, c, last = rr, cc, (dr, dc)
        path.append((r, c))
    return path[::-1]


def _visible(a: np.ndarray, b: np.ndarray, safe: np.ndarray, res: float) -> bool:
    """Whether every sample (spaced <= res / 2) of segment a-b lies in a safe cell."""
    n = int(math.ceil(math.hypot(*(b - a)) / (0.5 * res))) + 1
    pts = a + np.linspace(0.0, 1.0, max(n, 2))[:, None] * (b - a)
    return bool(_lookup(safe, res, pts, outside=False).all())


def _shortcut(pts: np.ndarray, safe: np.ndarray, res: float) -> np.ndarray:
    """Greedy line-of-sight shortcutting (galloping search for the farthest visible node)."""
    out, i, n = [pts[0]], 0, len(pts)
    while i < n - 1:
        good, step = i + 1, 1
        while good < n - 1:
            cand = min(good + step, n - 1)
            if _visible(pts[i], pts[cand], safe, res):
                good, step = cand, step * 2
            elif step == 1:
                break
            else:
                step //= 2
        out.append(pts[good])
        i = good
    return np.array(out)


def _poses_along(tour: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) poses evenly spaced along the polyline, headings along it, smoothed."""
    keep = np.concatenate([[True], np.hypot(*np.diff(tour, axis=0).T) > 1e-9])
    tour = tour[keep]
    if len(tour) < 2:       # nowhere to go: turn on the spot so that the room is seen
        theta = rng.uniform(-math.pi, math.pi) + np.linspace(0, 2 * math.pi, n, endpoint=False)
        return np.column_stack([np.full(n, tour[0, 0]), np.full(n, tour[0, 1]), wrap_angle(theta)])
    seg = np.diff(tour, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    s = np.linspace(0.0, cum[-1], n)
    x, y = np.interp(s, cum, tour[:, 0]), np.interp(s, cum, tour[:, 1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    theta = np.unwrap(np.arctan2(seg[k, 1], seg[k, 0]))
    spacing = cum[-1] / max(n - 1, 1)
    half = min(n, max(2, int(math.ceil(HEADING_SMOOTHING / spacing))))
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    theta = np.convolve(np.pad(theta, half, mode="edge"), kernel, mode="valid")
    return np.column_stack([x, y, wrap_angle(theta)])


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
    ok = _lookup(clear, res, centre + s[:, None] * u, outside=-1.0) >= radius + 0.05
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
