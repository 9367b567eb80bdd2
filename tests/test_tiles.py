"""Tile geometry, blending weights, seeds, shards, keyframes and the automatic size (no cluster)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.config import Settings, resolve_settings
from abhm_cli.config_tiles import KeyframeSettings
from abhm_cli.errors import UsageError
from abhm_cli.keyframes import REASON, keyframes
from abhm_cli.samples import build_samples
from abhm_cli.scan import Scan
from abhm_cli.shards import ShardWriter, read_shard, shard_samples
from abhm_cli.simulate import SimulationSettings, simulate
from abhm_cli.tiles import (DensityHistogram, TileGrid, auto_tile_size, parse_tile_key, smootherstep, tile_key,
                            tile_memory, tile_seed)


def test_weights_are_a_partition_of_unity_with_continuous_gradients() -> None:
    grid = TileGrid(4.0, 1.0, origin=(0.3, -0.2))
    rng = np.random.default_rng(0)
    xy = rng.uniform(-9, 9, (5000, 2))
    total = sum(grid.weight(xy, (i, j)) for i in range(-4, 4) for j in range(-4, 4))
    np.testing.assert_allclose(total, 1.0, atol=1e-12)
    # Nonnegative, zero outside the support, one in the core away from the blend.
    w = grid.weight(xy, (0, 0))
    x0, y0, x1, y1 = grid.support((0, 0))
    outside = (xy[:, 0] <= x0) | (xy[:, 0] >= x1) | (xy[:, 1] <= y0) | (xy[:, 1] >= y1)
    assert (w >= 0).all() and (w[outside] == 0).all()
    c0, d0, c1, d1 = grid.core((0, 0))
    deep = (xy[:, 0] > c0 + grid.blend) & (xy[:, 0] < c1 - grid.blend) & (xy[:, 1] > d0 + grid.blend) & (xy[:, 1] < d1 - grid.blend)
    assert deep.any() and (w[deep] == 1).all()
    # Slope continuous: finite differences on a fine line change by O(step) between neighbours.
    x = np.linspace(-3, 8, 200001)
    a = grid.axis_weight(x, 0, 0)
    slope = np.diff(a) / np.diff(x)
    assert np.abs(np.diff(slope)).max() < 1e-3
    assert smootherstep(np.array([0.0, 0.5, 1.0])).tolist() == [0.0, 0.5, 1.0]


def test_tile_spans_and_keys() -> None:
    grid = TileGrid(10.0, 2.0)
    assert grid.core((1, -1)) == (10.0, -10.0, 20.0, 0.0)
    assert grid.region((1, -1)) == (8.0, -12.0, 22.0, 2.0)
    assert grid.index_span(0.5, 9.5, 0, 0.0) == (0, 0)
    assert grid.index_span(0.5, 9.5, 0, 1.0) == (-1, 1)
    assert set(grid.tiles_meeting((1, 1, 2, 2), 0.0)) == {(0, 0)}
    assert parse_tile_key(tile_key((-3, 12))) == (-3, 12)
    with pytest.raises(ValueError):
        TileGrid(1.0, 2.0)


def test_tile_seeds_depend_on_seed_and_index_only() -> None:
    seeds = {tile_seed(0, (i, j)) for i in range(-5, 5) for j in range(-5, 5)}
    assert len(seeds) == 100
    assert tile_seed(7, (2, -3)) == tile_seed(7, (2, -3)) != tile_seed(8, (2, -3))
    assert 0 <= tile_seed(2**40, (-(2**20), 2**20)) < 2**31


@pytest.fixture(scope="module")
def world_samples():
    sim = simulate(SimulationSettings(width=16, height=11, scans=60, seed=5))
    return sim, build_samples(iter(sim.scans), Settings().samples)


def test_shards_keep_every_sample_of_a_tile_region(tmp_path: Path, world_samples) -> None:
    _, samples = world_samples
    grid = TileGrid(6.0, 1.0)
    writer = ShardWriter(tmp_path, grid)
    half = len(samples.beams) // 2        # two calls: counts carry across batches
    first = samples.beams.select(np.arange(len(samples.beams)) < half)
    second = samples.beams.select(np.arange(len(samples.beams)) >= half)
    writer.add_beams(first)
    writer.add_beams(second)
    hits = samples.points.xy
    free = samples.free
    for index, counts in writer.counts.items():
        points, segments = read_shard(writer.path(index))
        x0, y0, x1, y1 = grid.region(index)
        inside = (hits[:, 0] >= x0) & (hits[:, 0] < x1) & (hits[:, 1] >= y0) & (hits[:, 1] < y1)
        assert points.shape[0] == int(inside.sum()) == counts.points
        # Every clipped segment lies in the region.
        ends = np.stack([segments["ox"] + segments["length"] * segments["dx"],
                         segments["oy"] + segments["length"] * segments["dy"]], axis=1)
        for xy in (np.stack([segments["ox"], segments["oy"]], axis=1), ends):
            assert (xy[:, 0] >= x0 - 1e-4).all() and (xy[:, 0] <= x1 + 1e-4).all()
            assert (xy[:, 1] >= y0 - 1e-4).all() and (xy[:, 1] <= y1 + 1e-4).all()
        # The free samples of the region: expected count of the beams' segment shares, within one.
        d = np.linspace(0, 1, 400)[None, :]
        px = free.ox[:, None] + d * free.length[:, None] * free.dx[:, None]
        py = free.oy[:, None] + d * free.length[:, None] * free.dy[:, None]
        share = ((px >= x0) & (px < x1) & (py >= y0) & (py < y1)).mean(axis=1)
        expected = float((share * free.count).sum())
        assert abs(counts.free - expected) <= 0.01 * expected + 2
        assert int(segments["count"].sum()) == counts.free
    # A tile's samples as Samples: the trainer's view (points + segments, each its own origin).
    index = max(writer.counts, key=lambda k: writer.counts[k].samples)
    s = shard_samples(*read_shard(writer.path(index)))
    assert len(s) == writer.counts[index].samples
    assert s.free.points == writer.counts[index].free
    held = np.unique(s.points.scan)[:5]
    assert len(shard_samples(*read_shard(writer.path(index)), held=held)) < len(s)


def test_segments_inside_one_region_keep_their_counts(tmp_path: Path) -> None:
    grid = TileGrid(100.0, 2.0)
    writer = ShardWriter(tmp_path, grid)
    n = 50
    writer.add_segments(np.full(n, 10.0), np.full(n, 10.0), np.zeros(n), np.arange(n), np.ones(n, np.float32),
                        np.zeros(n, np.float32), np.full(n, 5.0, np.float32), np.arange(1, n + 1, dtype=np.int32))
    _, segments = read_shard(writer.path((0, 0)))
    assert segments["count"].tolist() == list(range(1, n + 1))
    assert set(writer.counts) == {(0, 0)}


def test_shard_bytes_equal_path(tmp_path: Path, world_samples) -> None:
    _, samples = world_samples
    writer = ShardWriter(tmp_path, TileGrid(8.0, 1.5))
    writer.add_beams(samples.beams)
    path = writer.path(next(iter(writer.counts)))
    a, b = read_shard(path), read_shard(path.read_bytes())
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    with pytest.raises(ValueError):
        read_shard(b"nonsense" * 4)


def test_keyframes_keep_scans_that_moved_or_turned() -> None:
    def scan(i: int, x: float, theta: float) -> Scan:
        return Scan(i, i * 0.1, x, 0.0, theta, np.zeros(1), np.ones(1))

    scans = [scan(0, 0.0, 0.0), scan(1, 0.05, 0.0), scan(2, 0.12, 0.0), scan(3, 0.13, 0.2), scan(4, 0.14, 3.1),
             scan(5, 0.15, -3.1)]
    dropped: dict[str, int] = {}
    kept = list(keyframes(iter(scans), KeyframeSettings(min_travel=0.1, min_rotation_deg=10), dropped))
    # 1: moved 0.05; 2: moved 0.12; 3: turned 11.5 deg; 4: turned; 5: turned 0.08 rad through +-pi, moved 0.01.
    assert [s.index for s in kept] == [0, 2, 3, 4]
    assert dropped == {REASON: 2}
    assert len(list(keyframes(iter(scans), KeyframeSettings()))) == 6


def test_tile_and_keyframe_settings_are_validated() -> None:
    settings = resolve_settings(None, {"tiles.size": "15", "tiles.scheduler": "tcp://127.0.0.1:8786"})
    assert settings.tiles.enabled and settings.tiles.size_metres() == 15.0
    assert resolve_settings(None, {"tiles.size": "auto"}).tiles.size_metres() is None
    assert not Settings().tiles.enabled
    for flags, message in (({"tiles.size": "-3"}, "tiles.size must be a number > 0 and <= 200000 or 'auto', not '-3'"),
                           ({"tiles.size": "big"}, "tiles.size must be a number > 0 and <= 200000 or 'auto'"),
                           ({"tiles.scheduler": "127.0.0.1:8786"}, "a scheduler address like tcp://HOST:PORT"),
                           ({"tiles.workers": -1}, "tiles.workers must be an integer in [0, 4096]"),
                           ({"tiles.connect_timeout": 0}, "tiles.connect_timeout must be > 0"),
                           ({"keyframes.min_travel": -1}, "keyframes.min_travel must be >= 0"),
                           ({"tiles.margin": 0.5}, "less than the kernel radius 0.735 m"),
                           ({"tiles.size": "1"}, "smaller than the tile margin 1.47 m")):
        with pytest.raises(UsageError, match=re.escape(message)):
            resolve_settings(None, flags)
    # Given as a flag, the message names the flag (the RULES mechanism, as for every setting).
    from abhm_cli.cli import FLAG_NAMES

    with pytest.raises(UsageError, match=re.escape("--tile-size (tiles.size) must be")):
        resolve_settings(None, {"tiles.size": "0"}, labels=FLAG_NAMES)
    # and from the environment, like every section
    assert resolve_settings(None, {}, environ={"ABHM_TILES_SIZE": "25"}).tiles.size_metres() == 25.0


def test_auto_size_fits_the_budget(world_samples) -> None:
    _, samples = world_samples
    histogram = DensityHistogram()
    free = samples.free
    histogram.add(samples.points.xy, np.stack([free.ox, free.oy], 1), np.stack([free.dx, free.dy], 1).astype(float),
                  free.length.astype(float), free.count)
    _, points, _, free_counts = histogram.cells()
    assert points.sum() == samples.occupied and abs(free_counts.sum() - free.points) < 1e-6 * free.points
    roomy = auto_tile_size(histogram, 0.35, 1.47, 64 << 30, 1)
    assert roomy is not None and roomy.size >= 15          # the whole world fits one tile's hinge cap
    tight = auto_tile_size(histogram, 0.35, 1.47, tile_memory(20_000, 20_000, 2000), 1)
    assert tight is not None and tight.size < roomy.size and tight.worst_memory <= tile_memory(20_000, 20_000, 2000)
    assert auto_tile_size(histogram, 0.35, 1.47, 1 << 20, 1) is None
    # Two workers: a size that gives each a tile wins over a larger one.
    two = auto_tile_size(histogram, 0.35, 1.47, 64 << 30, 4)
    assert two is not None and two.tiles >= 4


def test_tile_progress_shows_tiles_done_and_eta() -> None:
    import io

    from abhm_cli.progress import CountProgress

    stream = io.StringIO()
    bar = CountProgress(10, stream=stream, enabled=True)
    bar.start -= 30.0                       # 30 s in, 3 of 10 tiles done: 70 s to go
    bar.update(3)
    bar.close()
    text = stream.getvalue()
    assert "3/10" in text and "ETA 0:01:10" in text
    assert CountProgress(5, stream=io.StringIO()).text(0).endswith("ETA --:--")


def test_inspect_auto_tile_size(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from abhm_cli.cli import main
    from abhm_cli.formats.csv_scans import write_csv_scans

    log = tmp_path / "w.csv"
    write_csv_scans(log, simulate(SimulationSettings(width=16, height=11, scans=40, seed=2)).scans)
    r = CliRunner().invoke(main, ["inspect", str(log), "--tile-size", "auto", "--workers", "2", "--json"])
    assert r.exit_code == 0, r.output
    import json

    tiles = json.loads(r.output)["tiles"]
    assert tiles["auto"].startswith("auto: ") and tiles["count"] >= 2 and tiles["size"] in (5.0, 7.5, 10.0, 15.0)


def _peak_bytes(run) -> int:
    import tracemalloc

    tracemalloc.start()
    try:
        run()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_ingest_memory_does_not_grow_with_the_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Shards are written batch by batch: 4x the scans, about the same peak memory."""
    from abhm_cli import tiled_build
    from abhm_cli.formats.csv_scans import write_csv_scans
    from abhm_cli.inputs import describe_inputs

    monkeypatch.setattr(tiled_build, "INGEST_BATCH", 40)
    peaks = []
    for scans in (120, 480):
        log = tmp_path / f"w{scans}.csv"
        write_csv_scans(log, simulate(SimulationSettings(width=16, height=11, scans=scans, seed=1)).scans)
        inputs = describe_inputs([log])
        grid = TileGrid(6.0, 1.47)
        peaks.append(_peak_bytes(lambda: tiled_build.ingest(inputs, Settings(), grid, tmp_path / f"s{scans}")))
    assert peaks[1] < 1.5 * peaks[0], peaks


def test_simulation_stream_memory_does_not_grow_with_the_scans() -> None:
    from abhm_cli.simulate import SimulationStream

    def run(scans: int) -> None:
        for _ in SimulationStream(SimulationSettings(width=16, height=11, scans=scans, beams=361, seed=1), chunk=50):
            pass

    small, large = _peak_bytes(lambda: run(150)), _peak_bytes(lambda: run(600))
    assert large < 1.3 * small, (small, large)
