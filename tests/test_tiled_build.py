"""Tiled builds on real Dask clusters: an embedded LocalCluster of two processes, a `dask scheduler` plus
`dask worker` started as subprocesses on 127.0.0.1, a worker killed mid-tile, the client killed
mid-build and resumed, an unreachable scheduler; and queries of the tiled model (blending, seams,
memory). No mocks of Dask. Tiles are tiny and train few steps: the mechanics are under test here.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from abhm_cli.cli import main
from abhm_cli.config import resolve_settings
from abhm_cli.distributed import Engine, connect, train_tile
from abhm_cli.errors import UsageError
from abhm_cli.formats.csv_scans import write_csv_scans
from abhm_cli.formats.tiled_model_npz import is_tiled
from abhm_cli.model_file import open_model
from abhm_cli.raster import RasterGrid
from abhm_cli.simulate import SimulationSettings, simulate
from abhm_cli.tiled_build import _task, build_tiled
from abhm_cli.tiled_model import TiledModel

pytestmark = pytest.mark.slow

FLAGS = {"tiles.size": "8", "train.iterations": 80, "train.batch_size": 256, "holdout.spec": "blocks:0.1:10",
         "train.seed": 0, "tiles.workers": 2}
CLI_FLAGS = ["--tile-size", "8", "--iterations", "80", "--batch-size", "256", "--holdout", "blocks:0.1:10",
             "--seed", "0", "--workers", "2"]
ABHM = [sys.executable, "-m", "abhm_cli"]
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _posterior(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files if k.startswith("tiles/") or k == "held_out_scans"}


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tiled") / "world.csv"
    write_csv_scans(path, simulate(SimulationSettings(width=14, height=9, scans=90, seed=4)).scans)
    return path


@pytest.fixture(scope="module")
def cluster():
    """An embedded LocalCluster of two worker processes, shared by the tests of this module."""
    from abhm_cli.config_tiles import TileSettings

    with connect(TileSettings(workers=2)) as engine:
        yield engine


@pytest.fixture(scope="module")
def built(log: Path, cluster: Engine) -> Path:
    """One build on the LocalCluster of two worker processes."""
    out = log.parent / "local"
    result = build_tiled([log], out, resolve_settings(None, FLAGS), progress=False, client=cluster.client,
                         keep_tiles=True)
    assert result.workers == 2 and result.trained == result.tiles >= 6 and result.reused == 0
    return out


def test_build_starts_and_stops_its_own_local_cluster(log: Path, tmp_path: Path) -> None:
    """Without a client, build_tiled starts LocalCluster(n_workers=2, processes=True) and closes it."""
    settings = resolve_settings(None, {**FLAGS, "train.iterations": 5})
    result = build_tiled([log], tmp_path / "own", settings, progress=False)
    assert result.workers == 2 and result.address.startswith("tcp://127.0.0.1:")
    assert open_model(tmp_path / "own" / "model.npz").meta.training.steps == 5
    # What a finished build leaves: its outputs, no shards, no lock.
    assert sorted(p.name for p in (tmp_path / "own").iterdir()) == ["build.json", "config.yaml", "model.npz",
                                                                    "poses.tum"]
    assert (tmp_path / "own" / "poses.tum").read_text().count("\n") > 80
    with pytest.raises(UsageError, match="the tiled build finished"):
        build_tiled([log], tmp_path / "own", settings, resume=True, progress=False)


def test_local_cluster_build_writes_one_tiled_model(built: Path, log: Path) -> None:
    model = built / "model.npz"
    assert is_tiled(model)
    loaded = open_model(model)
    assert isinstance(loaded.model, TiledModel)
    meta = loaded.model.meta   # the tiled file's metadata (loaded.meta: what every model has, typed)
    assert meta["schema_version"] == 3 and meta["layout"] == "tiled" and meta["tiles"]["size"] == 8.0
    assert len(meta["tiles"]["tiles"]) >= 6 and loaded.held_out_scans.size > 0
    # Every tile shares the map's bias (its occupied fraction), as one untiled model would have.
    fraction = meta["training"]["occupied_fraction"]
    tile = loaded.model.tile(next(iter(loaded.model.tiles))).model
    assert abs(float(tile.bias_mean) - np.log(fraction / (1 - fraction))) < 1e-5
    # predict (raster and points), evaluate (with the map metrics) and inspect read it like an untiled model
    runner = CliRunner()
    r = runner.invoke(main, ["predict", str(model), "-o", str(built / "map"), "--resolution", "0.1"])
    assert r.exit_code == 0, r.output
    assert (built / "map.png").exists() and (built / "map_nav2.yaml").exists()
    points = built / "query.csv"
    points.write_text("x,y\n1.0,1.0\n5.5,4.0\n7.9,4.5\n-50,-50\n")
    r = runner.invoke(main, ["predict", str(model), "--points", str(points), "-o", str(built / "points.csv")])
    assert r.exit_code == 0, r.output
    rows = (built / "points.csv").read_text().splitlines()
    assert len(rows) == 5
    r = runner.invoke(main, ["evaluate", str(model), str(log), "-o", str(built / "report")])
    assert r.exit_code == 0, r.output
    assert "ABHM: AUC 0.9" in r.output and "wall precision" in r.output


def test_tiled_model_records_what_its_beams_observed(built: Path, log: Path, tmp_path: Path) -> None:
    """The map's observation record is the union of its tiles' (each from its clipped beams): the
    untiled record of the same training scans to within a few cells, and what publishing reads."""
    from abhm_cli.observation import ObservationRecord
    from abhm_cli.pipeline import build
    from abhm_cli.predict import published_points
    from abhm_cli.publish import MapRule

    loaded = open_model(built / "model.npz")
    assert loaded.frame_id == "map" and loaded.meta.observation is not None and loaded.meta.observation.runs > 0
    record = loaded.observation
    assert record is not None and record.cells == loaded.meta.observation.cells
    flat = {k: v for k, v in FLAGS.items() if not k.startswith("tiles.")}
    build([log], tmp_path / "flat", resolve_settings(None, {**flat, "train.iterations": 1}))
    untiled = open_model(tmp_path / "flat" / "model.npz")
    assert np.array_equal(untiled.held_out_scans, loaded.held_out_scans)
    assert untiled.observation is not None
    union = ObservationRecord.union(record.resolution, [record.runs, untiled.observation.runs]).cells
    common = record.cells + untiled.observation.cells - union
    assert common / union > 0.995, (record.cells, untiled.observation.cells, union)
    # Published: an unobserved point inside the tiles' bounds is unknown, an observed one known.
    xmin, ymin, xmax, ymax = loaded.meta.bounds
    grid = np.stack(np.meshgrid(np.linspace(xmin + 0.05, xmax - 0.05, 60), np.linspace(ymin + 0.05, ymax - 0.05, 40)),
                    axis=-1).reshape(-1, 2)
    seen = record.contains(grid)
    assert seen.any() and (~seen).any()
    xy = np.stack([grid[seen][0], grid[~seen][0]])
    rule = MapRule.from_settings(loaded.map_settings().map)
    published = published_points(loaded.model, xy, rule, loaded.coverage)  # type: ignore[arg-type]
    assert published.known.tolist() == [True, False] and np.isnan(published.occupancy[1])
    # build --json reports the record and the frame as an untiled build does
    r = CliRunner().invoke(main, ["build", str(log), "-o", str(tmp_path / "json"), *CLI_FLAGS, "--json"])
    assert r.exit_code == 0, r.output
    import json

    report = json.loads(r.stdout)
    assert report["frame_id"] == "map" and report["observation"]["cells"] == record.cells
    assert report["tiles"]["count"] == len(loaded.model.meta["tiles"]["tiles"])


def _tile_task(built: Path, key: str, settings, fingerprint: str | None = None):
    from abhm_cli.tiled_build import Manifest, _fingerprint, _grid, _model_settings

    data = Manifest.load(built / "tiles" / "manifest.json").data
    held = np.load(built / "tiles" / "held_out_scans.npy")
    model_print = fingerprint or _fingerprint({"ingest": data["ingest"], "model": _model_settings(settings),
                                               "held": held.tolist(), "fraction": data["occupied_fraction"]})
    return _task(Engine(None, True, 1, "-"), built / "tiles", key, _grid(data), settings, held,
                 data["occupied_fraction"], model_print)


def _largest_tile(built: Path) -> str:
    from abhm_cli.tiled_build import Manifest

    data = Manifest.load(built / "tiles" / "manifest.json").data
    return max(data["done"], key=lambda k: data["done"][k]["samples"])


def test_tile_result_is_bit_identical_in_this_process(built: Path) -> None:
    """A tile's result does not depend on where it ran: the worker's equals this process's."""
    key = _largest_tile(built)
    here = train_tile(_tile_task(built, key, resolve_settings(None, FLAGS)))
    with np.load(built / "tiles" / "results" / f"{key}.npz") as there:
        for name in ("position_mean", "weight_mean", "weight_std", "log_gamma_mean", "bias", "hinge_radius",
                     "hinge_spacing", "elbo"):
            assert np.array_equal(here[name], there[name]), name


def test_blending_is_exact_inside_and_seamless_across_borders(built: Path) -> None:
    model = TiledModel(built / "model.npz", cache_tiles=3)
    grid = model.grid
    xmin, ymin, xmax, ymax = model.meta["data_bounds"]
    raster = RasterGrid((xmin, ymin, xmax, ymax), 0.05)
    xs, ys = (torch.as_tensor(a, dtype=torch.float32) for a in raster.axis_centres())
    p, v = model.predict_grid(xs, ys)
    p = p.numpy().astype(np.float64)
    assert len(model._cache) <= 3 and (v.numpy() >= 0).all()
    # Points and the raster agree.
    gx, gy = np.meshgrid(xs.numpy()[::7], ys.numpy()[::5])
    pts = torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], 1), dtype=torch.float32)
    pp, _ = model.predict(pts)
    np.testing.assert_allclose(pp.numpy(), p[::5, ::7].ravel(), atol=2e-6)
    # Where a tile's weight is one the map is that tile's own model.
    index = max(model.tiles, key=lambda t: next(m["samples"] for m in model.meta["tiles"]["tiles"] if m["key"] == model.tiles[t]))
    x0, y0, x1, y1 = grid.core(index)
    inner = torch.tensor([[x0 + 0.5 * grid.size, y0 + 0.5 * grid.size], [x0 + grid.blend + 0.01, y1 - grid.blend - 0.01]])
    tile = model.tile(index)
    own, _ = tile.model.predict(inner, tile.table)
    mixed, _ = model.predict(inner)
    np.testing.assert_allclose(mixed.numpy(), own.numpy(), atol=1e-6)
    # No seam: the largest jump between neighbouring 0.05 m cells across tile borders (within the blend
    # of an edge) is no larger than inside tiles.
    cx, cy = xs.numpy().astype(np.float64), ys.numpy().astype(np.float64)
    mid_x, mid_y = (cx[1:] + cx[:-1]) / 2, (cy[1:] + cy[:-1]) / 2

    def near_edge(c: np.ndarray, axis: int) -> np.ndarray:
        rel = (c - grid.origin[axis]) / grid.size
        return np.abs(rel - np.round(rel)) * grid.size <= grid.blend

    jx = np.abs(np.diff(p, axis=1))                       # horizontal neighbours, (H, W-1)
    jy = np.abs(np.diff(p, axis=0))                       # vertical neighbours, (H-1, W)
    bx, by = near_edge(mid_x, 0)[None, :], near_edge(mid_y, 1)[:, None]
    border = np.concatenate([jx[np.broadcast_to(bx, jx.shape)], jy[np.broadcast_to(by, jy.shape)]])
    inside = np.concatenate([jx[np.broadcast_to(~bx & ~near_edge(cy, 1)[:, None], jx.shape)],
                             jy[np.broadcast_to(~by & ~near_edge(cx, 0)[None, :], jy.shape)]])
    assert border.size > 1000 and inside.size > 1000
    assert border.max() <= inside.max()
    model.close()


def test_a_tiled_raster_does_not_depend_on_the_tile_size(built: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from abhm_cli import predict

    model = TiledModel(built / "model.npz", cache_tiles=2)
    raster = RasterGrid(tuple(model.meta["data_bounds"]), 0.03)
    whole = [np.vstack([t[i] for t in predict.raster_tiles(model, raster)]) for i in (1, 2)]
    monkeypatch.setattr(predict, "TILE_CELLS", 5000)
    assert len(list(predict.raster_tiles(model, raster))) > 2
    tiled = [np.vstack([t[i] for t in predict.raster_tiles(model, raster)]) for i in (1, 2)]
    assert np.array_equal(whole[0], tiled[0]) and np.array_equal(whole[1], tiled[1])
    model.close()


def test_lazy_tiles_bound_memory(built: Path) -> None:
    model = TiledModel(built / "model.npz", cache_tiles=1)
    xmin, ymin, xmax, ymax = model.meta["data_bounds"]
    xs = torch.linspace(xmin, xmax, 50)
    for y in np.linspace(ymin, ymax, 12):
        model.predict_grid(xs, torch.tensor([float(y)]))
        assert len(model._cache) <= 1
    assert model.loads >= len(model.tiles)
    model.close()


def test_inspect_shows_the_tiles(log: Path) -> None:
    r = CliRunner().invoke(main, ["inspect", str(log), "--tile-size", "8", "--min-travel", "0.5"])
    assert r.exit_code == 0, r.output
    assert "tiles: " in r.output and "samples" in r.output and "keyframe" in r.output


def test_unreachable_scheduler_is_an_error_line(log: Path, tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{_free_port()}"
    started = time.monotonic()
    env = {**os.environ, "ABHM_TILES_CONNECT_TIMEOUT": "2"}
    proc = subprocess.run([*ABHM, "build", str(log), "-o", str(tmp_path / "out"), "--tile-size", "7",
                           "--scheduler", address], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"Error: {address}: cannot reach the Dask scheduler within 2 s")
    assert "Traceback" not in proc.stderr and time.monotonic() - started < 30
    assert not (tmp_path / "out").exists()


def test_bad_input_leaves_nothing_behind(tmp_path: Path, golden: Path, cluster: Engine) -> None:
    from abhm_cli.errors import InputError

    out = tmp_path / "bad"
    with pytest.raises(InputError, match="not a number"):
        build_tiled([golden / "carmen_bad_number.log"], out, resolve_settings(None, FLAGS), progress=False,
                    client=cluster.client)
    assert not out.exists()


def test_dask_scheduler_and_worker_processes_give_the_same_model(built: Path, log: Path, tmp_path: Path) -> None:
    """`dask scheduler` + `dask worker` in subprocesses; the tiles travel as bytes; bit-identical result."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True))
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(1, timeout=60)
        settings = resolve_settings(None, {**FLAGS, "tiles.scheduler": address})
        result = build_tiled([log], tmp_path / "remote", settings, progress=False)
        assert result.address == address and result.workers == 1
        local, remote = _posterior(built / "model.npz"), _posterior(tmp_path / "remote" / "model.npz")
        assert local.keys() == remote.keys()
        assert all(np.array_equal(local[k], remote[k]) for k in local)
    finally:
        for proc in reversed(procs):
            os.killpg(proc.pid, signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=15)


def test_worker_killed_mid_tile_is_retried_with_an_identical_result(built: Path, cluster: Engine) -> None:
    task = _tile_task(built, _largest_tile(built), resolve_settings(None, {**FLAGS, "train.iterations": 250}),
                      "kill-test")
    client = cluster.client
    future = client.submit(train_tile, task, key=task.key)
    deadline = time.monotonic() + 60
    victim = None
    while victim is None and time.monotonic() < deadline:
        victim = next((w for w, keys in client.processing().items() if task.key in keys), None)
        time.sleep(0.05)
    assert victim is not None, "the task never started"
    time.sleep(0.3)                               # well inside the tile's training
    pid = client.run(os.getpid, workers=[victim])[victim]
    os.kill(pid, signal.SIGKILL)
    result = future.result(timeout=120)
    assert victim not in client.who_has(future)[future.key]   # it ran again on another worker
    client.wait_for_workers(2, timeout=60)        # the nanny restarted the killed one
    reference = train_tile(task)
    for name in ("position_mean", "weight_mean", "weight_std", "log_gamma_mean", "bias", "elbo"):
        assert np.array_equal(result[name], reference[name]), name


def test_client_killed_mid_build_resumes_only_unfinished_tiles(built: Path, log: Path, tmp_path: Path,
                                                                cluster: Engine) -> None:
    out = tmp_path / "killed"
    manifest = out / "tiles" / "manifest.json"
    proc = subprocess.Popen([*ABHM, "build", str(log), "-o", str(out), *CLI_FLAGS], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    done_at_kill = 0
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                import json

                done_at_kill = len(json.loads(manifest.read_text())["done"])
            except (OSError, ValueError, KeyError):
                done_at_kill = 0
            if done_at_kill:
                break
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)          # the client and its LocalCluster's workers
        proc.wait(timeout=30)
    import json

    state = json.loads(manifest.read_text())
    finished = set(state["done"])
    assert 1 <= len(finished) < len(state["tiles"]), "the kill must land mid-build"
    assert not (out / "model.npz").exists()
    before = {k: (out / "tiles" / "results" / f"{k}.npz").stat().st_mtime_ns for k in finished}
    settings = resolve_settings(None, FLAGS, base=resolve_settings(None, {}).to_dict())
    result = build_tiled([log], out, settings, resume=True, progress=False, client=cluster.client, keep_tiles=True)
    assert result.reused == len(finished) and result.trained == len(state["tiles"]) - len(finished)
    assert all((out / "tiles" / "results" / f"{k}.npz").stat().st_mtime_ns == t for k, t in before.items())
    local, resumed = _posterior(built / "model.npz"), _posterior(out / "model.npz")
    assert local.keys() == resumed.keys()
    assert all(np.array_equal(local[k], resumed[k]) for k in local)


def _rewrite(source: Path, target: Path, change) -> None:
    """A copy of the model file ``source`` with ``change(name, array) -> array`` applied to its entries."""
    import json
    import zipfile

    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            with zin.open(info) as handle:
                array = np.lib.format.read_array(handle, allow_pickle=False)
            name = info.filename[:-4]
            if name == "meta":
                array = np.array(json.dumps(change(name, json.loads(str(array)))))
            else:
                array = change(name, array)
            with zout.open(info.filename, "w") as handle:
                np.lib.format.write_array(handle, array, allow_pickle=False)


def test_tiled_models_are_read_as_strictly_as_untiled_ones(built: Path, tmp_path: Path) -> None:
    from abhm_cli.errors import InputError
    from abhm_cli.formats.model_npz import load_model

    model = built / "model.npz"
    key = open_model(model).model.meta["tiles"]["tiles"][0]["key"]
    runner = CliRunner()

    def refused(name: str, change, message: str, query: bool = False) -> None:
        bad = tmp_path / f"{name}.npz"
        _rewrite(model, bad, change)
        args = ["predict", str(bad), "-o", str(tmp_path / name), "--resolution", "0.2"]
        r = runner.invoke(main, args)
        assert r.exit_code == 3, r.output
        assert r.output.startswith(f"Error: {bad}: ") and message in r.output and "Traceback" not in r.output
        assert not list(tmp_path.glob(f"{name}*.png"))

    refused("negative", lambda n, a: -np.abs(a) - 1 if n == f"tiles/{key}/weight_std" else a,
            f"corrupt tiled model: tile {key}: negative standard deviations in weight_std")
    refused("shape", lambda n, a: a[:-1] if n == f"tiles/{key}/position_mean" else a,
            f"corrupt tiled model: tile {key}: array 'tiles/{key}/position_mean' has shape")
    refused("count", lambda n, a: {**a, "model": {**a["model"], "hinges": a["model"]["hinges"] + 1}} if n == "meta"
            else a, "corrupt tiled model: model.hinges is")
    refused("newer", lambda n, a: {**a, "schema_version": 4} if n == "meta" else a,
            "model schema 4 is newer than this abhm reads (3)")
    refused("record", lambda n, a: a[:-1] if n == "observed_runs" else a,
            "corrupt tiled model: array 'observed_runs' has shape")
    refused("cells", lambda n, a: {**a, "observation": {**a["observation"], "cells": a["observation"]["cells"] + 1}}
            if n == "meta" else a, "corrupt tiled model: observed_runs hold")
    refused("runs", lambda n, a: {**a, "observation": {**a["observation"], "runs": 10**15}} if n == "meta" else a,
            "the observation record of this model")
    with pytest.raises(InputError, match="is a tiled model"):
        load_model(model)


def test_tiled_build_takes_the_directory_lock_and_checks_settings_first(log: Path, tmp_path: Path) -> None:
    from abhm_cli.locking import directory_lock

    out = tmp_path / "locked"
    out.mkdir()
    with directory_lock(out):
        with pytest.raises(UsageError, match="another abhm build is writing into this directory"):
            build_tiled([log], out, resolve_settings(None, FLAGS), progress=False)
    assert list(out.iterdir()) == []
    # A bad tile setting is exit 2 naming the flag, before anything is read or made.
    r = CliRunner().invoke(main, ["build", str(log), "-o", str(tmp_path / "bad"), "--tile-size", "1"])
    assert r.exit_code == 2 and "--tile-size (tiles.size) 1 m is smaller than the tile margin" in r.output
    assert not (tmp_path / "bad").exists()


def test_resume_keeps_the_settings_of_the_build(built: Path, log: Path) -> None:
    changed = resolve_settings(None, {**FLAGS, "train.iterations": 81})
    with pytest.raises(UsageError, match="train.iterations would change from 80 to 81"):
        build_tiled([log], built, changed, resume=True, progress=False)


def test_embedded_workers_run_without_the_dask_profiler(cluster: Engine) -> None:
    """The embedded cluster serves no dashboard, so its workers do not sample their stacks for one."""
    import dask

    def profiling() -> list[bool]:
        return list(cluster.client.run(lambda: dask.config.get("distributed.worker.profile.enabled")).values())

    assert profiling() == [False, False]
    cluster.client.restart()  # the nannies start new worker processes
    assert profiling() == [False, False]
    assert dask.config.get("distributed.worker.profile.enabled")  # the client's own configuration is untouched
