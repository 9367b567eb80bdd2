"""The simulated robot's tour (abhm_cli/simulate.py): greedy nearest-unvisited place by BFS on a
coarse grid of cells whose points all keep ``ROBOT_CLEARANCE`` from obstacles, shortcut by line of
sight, then sampled at evenly spaced poses along it with smoothed headings.
"""

from __future__ import annotations

import math

import numpy as np

from abhm_cli.errors import UsageError
from abhm_cli.scan import wrap_angle
from abhm_cli.simulated_world import World, lookup

ROBOT_CLEARANCE = 0.22           # metres; 0.2 promised (a 0.4 m robot), the rest absorbs the sampling of segments
MAX_STEP = 0.4                   # metres of tour per scan: the tour stops growing at scans * MAX_STEP
PLAN_CELL = 0.1                  # metres, nominal cell of the planning grid
HEADING_SMOOTHING = 1.5          # metres of path either side averaged into the heading
MIN_PLACES = 4                   # tour targets: random free spots are added up to this many

def plan_tour(world: World, clear: np.ndarray, n_scans: int, rng: np.random.Generator) -> np.ndarray:
    """A collision-free polyline (P, 2) visiting the world's places, nearest unvisited first."""
    res = world.resolution
    safe = clear >= ROBOT_CLEARANCE
    f = max(1, round(PLAN_CELL / res))
    hc, wc = safe.shape[0] // f, safe.shape[1] // f
    # A node is free only if every fine cell in it is safe: then so is every segment between
    # 8-neighbouring free nodes (it lies in the closure of the two nodes).
    nodes = np.asarray(safe[: hc * f, : wc * f].reshape(hc, f, wc, f).all(axis=(1, 3)))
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
    return bool(lookup(safe, res, pts, outside=False).all())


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


def poses_along(tour: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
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
