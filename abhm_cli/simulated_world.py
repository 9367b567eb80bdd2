"""The simulator's procedural worlds (abhm_cli/simulate.py): the ground-truth raster with its doors
and the places a tour visits, and the clearance map the tour and the moving discs keep to.

``rooms``: a grid of rooms joined by doors along a random spanning tree, plus a few extra doors;
``corridors``: horizontal corridors with side rooms, joined by one vertical corridor; ``clutter``: an
open hall with random boxes and discs; ``warehouse``: rack rows and aisles with a loading floor, for
large maps. Everything inside the outer walls is drawn on a raster of
``resolution`` cells, origin (0, 0), row 0 the lowest y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from abhm_cli.formats.ground_truth import Door

OUTER_WALL = 0.3
WALL_THICKNESS = (0.15, 0.3)
DOOR_WIDTH = (0.7, 1.0)          # metres, before the opening is snapped to whole cells (never below 0.7)
DOOR_MARGIN = 0.35               # doors keep this far from room corners
ROOM_SIZE = 5.0                  # nominal room size (rooms world)
SIDE_ROOM_WIDTH = 4.5            # nominal side-room width along a corridor
BAND_HEIGHT = 9.0                # corridors world: one horizontal corridor per band this tall
EXTRA_DOORS = 0.2                # rooms world: chance of a door on a wall outside the spanning tree
OBSTACLE_GAP = 1.4               # clutter world: free space kept between obstacles
RACK_DEPTH = 1.2                 # warehouse: a double-sided rack row
AISLE_WIDTH = (2.6, 3.4)         # warehouse: between rack rows
RACK_RUN = (16.0, 28.0)          # warehouse: metres of rack between cross aisles
CROSS_AISLE = 4.0
DOCK_DEPTH = 8.0                 # warehouse: open loading floor along the bottom wall, with pallets
PLACE_STEP = 6.0                 # warehouse: tour stops along each aisle
_EPS = 1e-9


class WorldSpec(Protocol):
    """What a world is built from (simulate.SimulationSettings)."""

    world: str
    width: float
    height: float
    resolution: float


@dataclass
class World:
    """A generated world before any sensing: the static raster and the places a tour visits."""

    occupied: np.ndarray          # (H, W) bool, origin (0, 0), row 0 = lowest y
    resolution: float
    places: list[tuple[float, float]]   # points the tour should visit
    doors: list[Door] = field(default_factory=list)





def build_world(settings: WorldSpec, rng: np.random.Generator) -> World:
    """The static world of ``settings.world`` (``simulate`` seeds ``rng`` from its world stream)."""
    builders = {"rooms": _rooms_world, "corridors": _corridors_world, "clutter": _clutter_world,
                "warehouse": _warehouse_world}
    return builders[settings.world](settings, rng)


def _solid(settings: WorldSpec) -> np.ndarray:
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


def _rooms_world(settings: WorldSpec, rng: np.random.Generator) -> World:
    grid, res = _solid(settings), settings.resolution
    xs = _split(OUTER_WALL, settings.width - OUTER_WALL, ROOM_SIZE, rng)
    ys = _split(OUTER_WALL, settings.height - OUTER_WALL, ROOM_SIZE, rng)
    for x0, x1 in xs:
        for y0, y1 in ys:
            _carve(grid, res, (x0, y0, x1, y1))
    doors = []
    for (i, j), (k, row) in _door_edges(len(xs), len(ys), rng):
        if k > i:   # wall between columns i and k, door along room row j
            doors.append(_door(grid, res, (xs[i][1], xs[k][0]), ys[j], True, rng))
        else:       # wall between rows j and row, door along room column i
            doors.append(_door(grid, res, (ys[j][1], ys[row][0]), xs[i], False, rng))
    places = [((x0 + x1) / 2, (y0 + y1) / 2) for x0, x1 in xs for y0, y1 in ys]
    return World(grid, res, places, doors)


def _corridors_world(settings: WorldSpec, rng: np.random.Generator) -> World:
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


def _clutter_world(settings: WorldSpec, rng: np.random.Generator) -> World:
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
        size: tuple[float, ...] = ((rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.6), rng.uniform(0, math.pi)) if box
                                   else (rng.uniform(0.15, 0.5),))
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


def _warehouse_world(settings: WorldSpec, rng: np.random.Generator) -> World:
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


def clearance(occ: np.ndarray, res: float, cap: float) -> np.ndarray:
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


def lookup(grid: np.ndarray, res: float, pts: np.ndarray, outside: float) -> np.ndarray:
    """Values of ``grid`` at the cells containing ``pts`` (N, 2); ``outside`` beyond the raster."""
    fc, fr = np.floor(pts[:, 0] / res), np.floor(pts[:, 1] / res)
    inside = (fc >= 0) & (fc < grid.shape[1]) & (fr >= 0) & (fr < grid.shape[0])
    vals = grid[np.where(inside, fr, 0).astype(np.int64), np.where(inside, fc, 0).astype(np.int64)]
    return np.where(inside, vals, outside)
