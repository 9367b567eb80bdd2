from __future__ import annotations

import math

import numpy as np
import pytest

from abhm_cli.errors import UsageError
from abhm_cli.formats.ground_truth import GroundTruth
from abhm_cli.map_metrics import doors_passable
from abhm_cli.raster import RasterGrid
from abhm_cli.simulate import WORLDS, Simulation, SimulationSettings, simulate
from abhm_cli.simulated_world import build_world

SMALL = dict(width=14.0, height=10.0, scans=80, beams=91)


def _small(**overrides: object) -> SimulationSettings:
    return SimulationSettings(**{**SMALL, **overrides})  # type: ignore[arg-type]


def _ranges(sim: Simulation) -> np.ndarray:
    return np.array([s.ranges for s in sim.scans])


def _poses(sim: Simulation) -> np.ndarray:
    return np.array([[s.x, s.y, s.theta] for s in sim.scans])


def _endpoints(sim: Simulation, nudge: float = 0.0) -> np.ndarray:
    """World points of every beam that returned, moved ``nudge`` metres further along the beam."""
    out = []
    for s in sim.scans:
        ok = np.isfinite(s.ranges) & (s.ranges < s.max_range)
        a = s.theta + s.angles[ok]
        r = s.ranges[ok] + nudge
        out.append(np.column_stack([s.x + r * np.cos(a), s.y + r * np.sin(a)]))
    return np.vstack(out)


def _dilate(mask: np.ndarray) -> np.ndarray:
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    rows = out.copy()
    out[:, 1:] |= rows[:, :-1]
    out[:, :-1] |= rows[:, 1:]
    return out


def _min_clearance(truth: GroundTruth, xy: np.ndarray) -> float:
    """Exact distance from the points to the nearest occupied cell square."""
    lo = np.argwhere(truth.occupied)[:, ::-1] * truth.resolution + np.array(truth.origin)
    hi = lo + truth.resolution
    best = math.inf
    for x, y in xy:
        dx = np.maximum(np.maximum(lo[:, 0] - x, 0.0), x - hi[:, 0])
        dy = np.maximum(np.maximum(lo[:, 1] - y, 0.0), y - hi[:, 1])
        best = min(best, float(np.hypot(dx, dy).min()))
    return best


@pytest.fixture(scope="module", params=WORLDS)
def noiseless(request: pytest.FixtureRequest) -> Simulation:
    return simulate(_small(world=request.param, range_noise=0.0, dropout=0.0, seed=3))


# ------------------------------------------------------------------------------ determinism


def test_same_seed_gives_identical_scans_and_truth() -> None:
    a, b = simulate(_small(moving_objects=2, seed=5)), simulate(_small(moving_objects=2, seed=5))
    np.testing.assert_array_equal(_ranges(a), _ranges(b))
    np.testing.assert_array_equal(_poses(a), _poses(b))
    np.testing.assert_array_equal(a.truth.occupied, b.truth.occupied)
    np.testing.assert_array_equal(a.truth.observed, b.truth.observed)
    assert a.moving == b.moving


def test_different_seed_differs() -> None:
    a, b = simulate(_small(seed=1)), simulate(_small(seed=2))
    assert not np.array_equal(a.truth.occupied, b.truth.occupied)
    assert not np.allclose(_poses(a), _poses(b))


def test_sensor_settings_do_not_change_world_or_path() -> None:
    a = simulate(_small(seed=4))
    b = simulate(_small(seed=4, range_noise=0.0, dropout=0.3, max_range=5.0))
    np.testing.assert_array_equal(a.truth.occupied, b.truth.occupied)
    np.testing.assert_array_equal(_poses(a), _poses(b))


# ------------------------------------------------------------------------------------ worlds


@pytest.mark.parametrize("world", WORLDS)
def test_worlds_have_solid_outer_walls_and_free_space(world: str) -> None:
    w = build_world(_small(world=world), np.random.default_rng(0))
    occ = w.occupied
    assert occ.shape == (200, 280)
    assert occ[:6].all() and occ[-6:].all() and occ[:, :6].all() and occ[:, -6:].all()   # 0.3 m walls
    assert 0.03 < occ[6:-6, 6:-6].mean() < 0.5


def test_worlds_differ_in_kind() -> None:
    grids = [build_world(_small(world=w), np.random.default_rng(0)).occupied for w in WORLDS]
    assert not np.array_equal(grids[0], grids[1]) and not np.array_equal(grids[1], grids[2])


def _free_component(occ: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    seen = np.zeros_like(occ)
    seen[start] = True
    while True:
        grown = _dilate(seen) & ~occ
        if (grown == seen).all():
            return seen
        seen = grown


@pytest.mark.parametrize("world", ["rooms", "corridors"])
def test_every_room_is_reachable_through_doors(world: str) -> None:
    w = build_world(SimulationSettings(world=world, seed=0), np.random.default_rng(11))
    rows = [int(y / w.resolution) for _, y in w.places]
    cols = [int(x / w.resolution) for x, _ in w.places]
    assert not w.occupied[rows, cols].any()
    reach = _free_component(w.occupied, (rows[0], cols[0]))
    assert reach[rows, cols].all()
    assert len(w.places) >= 12


@pytest.mark.parametrize(("world", "seed"), [("rooms", 0), ("rooms", 4), ("corridors", 0), ("corridors", 3)])
def test_doors_are_recorded_realistic_and_open_in_the_truth(world: str, seed: int) -> None:
    truth = simulate(SimulationSettings(world=world, seed=seed, scans=60, beams=31)).truth
    res = truth.resolution
    assert len(truth.doors) >= 5
    for door in truth.doors:
        assert 0.7 - 1e-9 <= door.width <= 1.0 + res + 1e-9
        assert abs(round(door.width / res) * res - door.width) < 1e-9          # whole cells
        assert 0.15 - 1e-9 <= door.depth <= 0.3 + 1e-9
        (cx, cy), (ux, uy) = door.centre, door.across
        along = np.array([-uy, ux])
        # the opening: free through the wall across its whole width ...
        s = np.linspace(-door.width / 2 + res / 2, door.width / 2 - res / 2, 9)
        t = np.linspace(-door.depth / 2 - 0.2, door.depth / 2 + 0.2, 9)
        pts = np.array([[cx, cy]]) + s[:, None, None] * along + t[None, :, None] * np.array([ux, uy])
        assert not truth.occupancy_at(pts.reshape(-1, 2)).any()
        # ... and its jambs, a cell beyond the width either side in the middle of the wall, are wall
        jambs = np.array([[cx, cy]]) + np.array([[-1.0], [1.0]]) * (door.width / 2 + res / 2) * along
        assert truth.occupancy_at(jambs).all()
    free = ~truth.occupied
    assert all(doors_passable(free, RasterGrid(truth.bounds, res), truth.doors))


def test_clutter_world_records_no_doors() -> None:
    assert simulate(_small(world="clutter", scans=10)).truth.doors == []


def test_tour_goes_through_doors() -> None:
    sim = simulate(SimulationSettings(world="rooms", seed=1, scans=300, beams=31))
    xy = _poses(sim)[:, :2]
    crossed = 0
    for door in sim.truth.doors:
        rel = xy - np.array(door.centre)
        across = rel @ np.array(door.across)
        along = rel @ np.array([-door.across[1], door.across[0]])
        inside = (np.abs(along) < door.width / 2) & (np.abs(across) < door.depth / 2 + 0.5)
        crossed += bool((across[inside] < 0).any() and (across[inside] > 0).any())
    assert crossed >= 5


def test_walls_are_at_least_three_cells_thick() -> None:
    w = build_world(SimulationSettings(world="rooms"), np.random.default_rng(2))
    occ = w.occupied
    # along every row and column, runs of occupied cells are never 1 or 2 cells long
    for grid in (occ, occ.T):
        padded = np.pad(grid.astype(np.int8), ((0, 0), (1, 1)))
        edges = np.diff(padded, axis=1)
        starts, ends = np.nonzero(edges == 1), np.nonzero(edges == -1)
        lengths = ends[1] - starts[1]
        assert lengths.min() >= 3


# --------------------------------------------------------------------------------- the path


def test_path_is_collision_free(noiseless: Simulation) -> None:
    assert _min_clearance(noiseless.truth, _poses(noiseless)[:, :2]) >= 0.2     # a 0.4 m wide robot


def test_path_moves_with_smooth_headings(noiseless: Simulation) -> None:
    poses = _poses(noiseless)
    steps = np.diff(poses[:, :2], axis=0)
    dist = np.hypot(steps[:, 0], steps[:, 1])
    assert dist.sum() > 10.0 and dist.max() < 0.6
    turn = np.abs((np.diff(poses[:, 2]) + math.pi) % (2 * math.pi) - math.pi)
    assert turn.max() < math.radians(60)
    motion = np.arctan2(steps[:, 1], steps[:, 0])
    assert np.mean(np.cos(motion - poses[:-1, 2])) > 0.7        # mostly looking where it goes


def test_tour_visits_many_rooms() -> None:
    settings = SimulationSettings(world="rooms", seed=1, beams=31)
    sim = simulate(settings)
    places = np.array(build_world(settings, np.random.default_rng(np.random.SeedSequence(1).spawn(4)[0])).places)
    xy = _poses(sim)[:, :2]
    near = np.hypot(xy[:, None, 0] - places[None, :, 0], xy[:, None, 1] - places[None, :, 1]) < 1.0
    assert near.any(axis=0).sum() >= 0.5 * len(places)


# ---------------------------------------------------------------------------------- sensing


def test_scan_fields() -> None:
    settings = _small(scans=12, beams=7, fov_deg=90.0, max_range=6.0)
    sim = simulate(settings)
    assert len(sim.scans) == 12
    for i, s in enumerate(sim.scans):
        assert s.index == i and s.t == pytest.approx(0.1 * i) and s.max_range == 6.0
        np.testing.assert_allclose(s.angles, np.radians(np.linspace(-45, 45, 7)))
        assert s.ranges.shape == (7,)
    assert sim.truth.resolution == 0.05 and sim.truth.origin == (0.0, 0.0)
    assert sim.truth.bounds == pytest.approx((0.0, 0.0, 14.0, 10.0))
    assert (sim.truth.world, sim.truth.seed) == ("rooms", 0)


def test_noiseless_hits_land_on_occupied_cells(noiseless: Simulation) -> None:
    near = GroundTruth(_dilate(noiseless.truth.occupied), noiseless.truth.observed, 0.05, (0.0, 0.0))
    ends = _endpoints(noiseless)
    assert len(ends) > 1000
    assert near.occupancy_at(ends).mean() > 0.99
    # the range is the exact entry into the hit cell: a hair further is inside it
    inside = noiseless.truth.occupancy_at(_endpoints(noiseless, nudge=1e-6))
    assert inside.mean() > 0.99


def test_observed_covers_beams_and_hit_cells(noiseless: Simulation) -> None:
    truth = noiseless.truth
    assert truth.observed_at(_endpoints(noiseless, nudge=1e-6)).mean() > 0.99
    assert truth.observed_at(_endpoints(noiseless, nudge=-0.1)).mean() > 0.99
    assert truth.observed_at(_poses(noiseless)[:, :2] + 0.05).mean() > 0.9
    assert 0.05 < truth.observed.mean() < 1.0
    assert not truth.observed_at(np.array([[-1.0, -1.0]])).any()


def test_dropped_beams_observe_nothing() -> None:
    sim = simulate(_small(dropout=1.0, scans=10))
    assert np.isnan(_ranges(sim)).all()
    assert not sim.truth.observed.any()


def test_dropout_and_no_return_encodings_at_their_rates() -> None:
    clean = simulate(_small(world="clutter", seed=6, range_noise=0.0, dropout=0.0, max_range=4.0))
    noisy = simulate(_small(world="clutter", seed=6, range_noise=0.01, dropout=0.1, max_range=4.0))
    r0, r = _ranges(clean), _ranges(noisy)
    assert not np.isnan(r0).any()
    dropped = np.isnan(r)
    assert abs(dropped.mean() - 0.1) < 0.02
    no_return = r0 == 4.0
    assert 0.05 < no_return.mean() < 0.95            # both kinds present with a 4 m range
    kept = ~dropped
    assert (r[kept & no_return] == 4.0).all()          # no-return: exactly max_range
    assert np.nanmax(r) == 4.0 and np.nanmin(r) > 0.15          # 0.2 m clearance, less the noise
    # a hit reads max_range only when the noise pushed it there
    assert (r0[kept & ~no_return & (r == 4.0)] > 4.0 - 0.06).all()


def test_range_noise_has_the_configured_std() -> None:
    clean = simulate(_small(seed=8, range_noise=0.0, dropout=0.0))
    noisy = simulate(_small(seed=8, range_noise=0.05, dropout=0.0))
    r0, r = _ranges(clean), _ranges(noisy)
    hits = r0 < 11.5
    err = r[hits] - r0[hits]
    assert abs(err.mean()) < 0.005 and err.std() == pytest.approx(0.05, rel=0.1)


# --------------------------------------------------------------------------- moving objects


def _free_hits(sim: Simulation) -> int:
    """Returns landing in cells that have no occupied cell within one cell in the static truth."""
    near = GroundTruth(_dilate(sim.truth.occupied), sim.truth.observed, 0.05, (0.0, 0.0))
    return int((near.occupancy_at(_endpoints(sim)) == 0).sum())


def test_moving_objects_hit_in_truth_free_cells_and_stay_out_of_truth() -> None:
    static = simulate(_small(world="clutter", seed=2, range_noise=0.0, dropout=0.0))
    dynamic = simulate(_small(world="clutter", seed=2, range_noise=0.0, dropout=0.0, moving_objects=3))
    assert len(dynamic.moving) == 3 and static.moving == []
    np.testing.assert_array_equal(static.truth.occupied, dynamic.truth.occupied)
    assert _free_hits(static) == 0
    assert _free_hits(dynamic) > 30


def test_moving_discs_keep_off_walls_and_robot() -> None:
    sim = simulate(_small(world="rooms", seed=9, moving_objects=4))
    times = np.array([s.t for s in sim.scans])
    poses = _poses(sim)
    assert len(sim.moving) == 4
    for disc in sim.moving:
        assert 0.3 <= disc.radius <= 0.5
        centres = disc.positions(times)
        assert np.hypot(*(centres - poses[:, :2]).T).min() >= disc.radius + 0.3
        ends = np.array([disc.start, disc.end])
        assert _min_clearance(sim.truth, ends) >= disc.radius
        assert 1.0 <= np.hypot(*(ends[1] - ends[0])) <= 8.0
        # back and forth, staying on the segment
        seg = ends[1] - ends[0]
        s = ((centres - ends[0]) @ seg) / (seg @ seg)
        assert s.min() >= -1e-9 and s.max() <= 1 + 1e-9


# ------------------------------------------------------------------------ settings and speed


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"world": "maze"}, "world must be one of"),
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": 0.2}, "resolution"),
        ({"width": 2.0}, "at least 3 metres"),
        ({"scans": 0}, "scans and beams"),
        ({"fov_deg": 400.0}, "fov_deg"),
        ({"max_range": 0.0}, "max_range"),
        ({"dropout": 1.5}, "dropout"),
        ({"moving_objects": -1}, "moving_objects"),
        ({"width": 3000.0, "height": 3000.0}, "exceed"),
    ],
)
def test_bad_settings_raise_usage_error(overrides: dict[str, object], match: str) -> None:
    with pytest.raises(UsageError, match=match):
        simulate(SimulationSettings(**overrides))  # type: ignore[arg-type]


def test_tiny_worlds_still_work() -> None:
    sim = simulate(SimulationSettings(world="clutter", width=3.0, height=3.0, scans=20, beams=11))
    assert len(sim.scans) == 20 and sim.truth.observed.any()
    one_room = simulate(SimulationSettings(world="rooms", width=8.0, height=6.0, scans=40, beams=11))
    xy = _poses(one_room)[:, :2]
    assert np.hypot(*np.diff(xy, axis=0).T).sum() > 2.0          # it still drives around
    assert _min_clearance(one_room.truth, xy) >= 0.2


def test_default_run_shape() -> None:
    sim = simulate(SimulationSettings())
    assert len(sim.scans) == 300 and sim.scans[0].ranges.shape == (181,)


def test_stream_equals_simulate_whatever_the_chunk() -> None:
    """SimulationStream casts a few scans at a time (memory bounded in the log's length) and gives
    simulate()'s scans and ground truth exactly."""
    from abhm_cli.simulate import SimulationStream

    settings = SimulationSettings(width=12, height=9, scans=37, seed=6, moving_objects=1)
    whole = simulate(settings)
    stream = SimulationStream(settings, chunk=5)
    scans = list(stream)
    assert len(scans) == 37
    for a, b in zip(whole.scans, scans):
        assert (a.index, a.t, a.x, a.y, a.theta) == (b.index, b.t, b.x, b.y, b.theta)
        assert np.array_equal(a.ranges, b.ranges, equal_nan=True)
    assert np.array_equal(stream.truth().observed, whole.truth.observed)
    with pytest.raises(RuntimeError):
        SimulationStream(settings).truth()


def test_warehouse_world_has_rack_rows_and_aisles() -> None:
    world = build_world(SimulationSettings(world="warehouse", width=60, height=40), np.random.default_rng(0))
    occ = world.occupied
    # Rack rows: rows of cells occupied over long runs, aisles between them free end to end.
    inner = occ[10:-10, 10:-10]
    run = inner.mean(axis=1)
    assert (run > 0.5).sum() >= 5 * 20 and (run == 0).sum() >= 3 * 40
    assert len(world.places) > 20
