"""The tile engine: one task per tile on Dask distributed (GUIDE §8 Dask).

Without a scheduler address an embedded ``LocalCluster(n_workers=N, threads_per_worker=1,
processes=True)`` runs the tiles; with ``tiles.scheduler`` (``--scheduler tcp://HOST:PORT``) the
build joins a running cluster (``dask scheduler`` + ``dask worker ADDRESS --nworkers 1 --nthreads 1``,
dask-kubernetes, dask-jobqueue, ...). A task is a pure function of its inputs, a ``TileTask`` (the
tile's shard as a path on a shared disk or as its bytes, the settings, the tile's seed, its region,
the held-out scans, the map's occupied fraction), and returns the tile's posterior as plain arrays.
That is what makes Dask's rescheduling safe: when a worker dies mid-tile the scheduler runs the task
again elsewhere and the result is bit-identical (same torch build and CPU type; one torch thread per
task, deterministic kernels). The client keeps at most ``window`` tasks in flight, so only their
shards are in transit.

``fit_tile`` is the one place a tile is trained: the single-model path of ``pipeline.build``
(``plan_hinges`` over the tile's own samples, ``make_model``, ``Trainer``), one torch thread and no
batch-preparing thread (``TILE_PREFETCH``: a Dask worker is one core's worth of work).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import resource
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli.config import Settings
from abhm_cli.config_tiles import TileSettings
from abhm_cli.errors import AbhmError, ClusterError
from abhm_cli.model.abhm import posterior_arrays
from abhm_cli.model.build import hinge_bounds, make_model, plan_hinges
from abhm_cli.observation import observe_samples
from abhm_cli.scan import Samples
from abhm_cli.shards import read_shard, shard_samples
from abhm_cli.tiles import Bounds, TileIndex, intersect, tile_key
from abhm_cli.train import Trainer, history_array

# Entries of a task's result that are not posterior arrays (they vary between runs).
RUN_INFO = ("train_seconds", "peak_rss")
# Whether a tile's trainer prepares the next batch in a second thread. A Dask worker runs one task per
# thread and one worker per core, so the helper would borrow another worker's core: measured on two
# Intel tiles (benchmarks/results/tile_prefetch.md) it costs about 10 % more CPU per step (22.8 against
# 20.8 ms with both workers busy), which is what wall time follows when every core is busy.
TILE_PREFETCH = False
# The embedded cluster's workers run without Dask's statistical profiler: it samples every thread's
# stack every 10 ms for a dashboard the embedded cluster does not serve, 3-4 % of a core per worker
# on the event loop and a GIL hand-off each time. With it, a tile took 14 % more CPU time with both
# cores training than with one, and 2 workers built the 100 M-sample warehouse 1.68x faster than 1;
# without it 1 % and 1.88x (benchmarks/results/scale_tiles.md).
# A cluster the user runs (``tiles.scheduler``) keeps its own configuration.
EMBEDDED_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


def fit_tile(samples: Samples, settings: Settings, seed: int, region: Bounds, occupied_fraction: float,
             prefetch: bool = TILE_PREFETCH) -> dict[str, np.ndarray]:
    """Train one tile on ``samples`` (already cut to ``region``) and return its posterior arrays.

    Hinges are planned from the tile's own samples (``plan_hinges``; the bounding-box placements fill
    the samples' extent plus ``model.bounds_margin``, clipped to the region); every random draw
    follows ``seed``. The bias is the map's ``occupied_fraction``, not the tile's, so that every tile
    answers unobserved space as the untiled model does. Torch runs ``train.threads`` threads (default
    one: one per Dask thread); the caller's thread count is restored.
    """
    extent = hinge_bounds(samples.extent_points(), settings.model.bounds_margin)
    bounds = intersect(extent, region) or region
    threads = torch.get_num_threads()
    train_settings = dataclasses.replace(settings.train, seed=seed, threads=settings.train.threads or 1)
    try:
        torch.manual_seed(seed)
        plan = plan_hinges(samples, bounds, settings.model, seed)
        model = make_model(plan, settings.model, occupied_fraction)
        with tempfile.TemporaryDirectory(prefix="abhm-tile-") as tmp:
            trainer = Trainer(model, samples, train_settings, Path(tmp) / "checkpoint.npz")
            result = trainer.train(prefetch=prefetch)
    finally:
        torch.set_num_threads(threads)
    arrays = posterior_arrays(model)
    arrays["elbo"] = history_array(result.history)
    arrays["hinge_bounds"] = np.array(bounds, dtype=np.float64)
    arrays["steps"] = np.array(result.steps, dtype=np.int64)
    arrays["surface_hinges"] = np.array(plan.surface_hinges, dtype=np.int64)
    return arrays


class TileFailed(Exception):
    """A tile's training stopped for a reason the user must fix (e.g. it diverged). Plain arguments
    only, so that it crosses from a worker to the client intact."""

    def __init__(self, key: str, message: str, exit_code: int) -> None:
        super().__init__(key, message, exit_code)
        self.key, self.message, self.exit_code = key, message, exit_code


class TileError(AbhmError):
    """``TileFailed`` in the client: ``Error: tile <i>_<j>: <why>`` with the cause's exit code."""

    def __init__(self, failed: TileFailed) -> None:
        super().__init__(f"tile {failed.key}", failed.message)
        self.exit_code = failed.exit_code


@dataclass
class TileTask:
    index: TileIndex
    shard: str | bytes                  # a path the worker can read, or the shard's bytes
    settings: dict[str, Any]            # Settings.to_dict()
    seed: int
    region: Bounds
    occupied_fraction: float            # of the map's training samples: the bias of every tile
    held: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    fingerprint: str = ""               # of everything above but the shard's form: names the task

    @property
    def key(self) -> str:
        return f"abhm-tile-{tile_key(self.index)}-{self.fingerprint[:16]}"


def train_tile(task: TileTask) -> dict[str, np.ndarray]:
    """The task: shard -> Samples (held-out scans removed) -> ``fit_tile``, plus the observation
    record of the tile's samples (``observed_runs``: the cells its beams, clipped to its region,
    observed; the client joins the tiles' records into the map's). A tile left without samples by
    the hold-out returns only its counts."""
    points, segments = read_shard(task.shard)
    samples = shard_samples(points, segments, task.held)
    counts = np.array([len(samples), samples.occupied], dtype=np.int64)
    if len(samples) == 0:
        return {"counts": counts}
    started = time.monotonic()
    settings = Settings.from_dict(task.settings, source="tile task")
    try:
        arrays = fit_tile(samples, settings, task.seed, task.region, task.occupied_fraction)
        arrays["observed_runs"] = observe_samples(samples, settings.observation.resolution).runs
    except AbhmError as exc:
        raise TileFailed(tile_key(task.index), exc.message, exc.exit_code) from None
    arrays["counts"] = counts
    arrays["train_seconds"] = np.array(time.monotonic() - started)
    arrays["peak_rss"] = np.array(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, dtype=np.int64)
    return arrays


# -- clusters --------------------------------------------------------------------------------------
@dataclass
class Engine:
    client: Any                      # distributed.Client
    local: bool                      # an embedded LocalCluster: workers share this machine's disk
    workers: int
    address: str


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def warm_worker() -> int:
    """Run on every worker when the build connects: the imports and torch's first operations (about
    a second) would otherwise land in the first tile's time."""
    import abhm_cli.train  # noqa: F401

    torch.zeros(8).exp_().sum()
    return os.getpid()


@contextmanager
def connect(settings: TileSettings) -> Iterator[Engine]:
    """A client of the scheduler at ``settings.scheduler``, or of an embedded LocalCluster."""
    from distributed import Client, LocalCluster

    for name in ("distributed", "tornado"):
        logging.getLogger(name).setLevel(logging.ERROR)
    cluster = None
    if settings.scheduler:
        try:
            client = Client(settings.scheduler, timeout=settings.connect_timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClusterError(settings.scheduler, f"cannot reach the Dask scheduler within "
                                                   f"{settings.connect_timeout:g} s ({exc})") from None
        try:
            client.wait_for_workers(1, timeout=settings.connect_timeout)
        except (OSError, TimeoutError) as exc:
            client.close()
            raise ClusterError(settings.scheduler, f"the Dask scheduler has no workers after "
                                                   f"{settings.connect_timeout:g} s ({exc.__class__.__name__}); start "
                                                   "some with `dask worker ADDRESS --nworkers 1 --nthreads 1`"
                               ) from None
        workers = len(client.scheduler_info().get("workers", {}))
    else:
        workers = settings.workers or default_workers()
        # config: each worker's nanny applies it to every worker process it starts, restarts included
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR, config=EMBEDDED_WORKER_CONFIG)
        client = Client(cluster)
    try:
        client.run(warm_worker)
        yield Engine(client, cluster is not None, workers, str(client.scheduler.address))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def engine_of(client: Any) -> Engine:
    """An Engine over a client the caller made (and closes), e.g. of a dask-jobqueue cluster. Its
    workers read shard paths only when the scheduler is on this machine."""
    address = str(client.scheduler.address)
    local = address.startswith(("inproc://", "tcp://127.", "tcp://localhost"))
    client.run(warm_worker)
    return Engine(client, local, len(client.scheduler_info().get("workers", {})), address)


def run_tiles(engine: Engine, keys: list[str], make_task: Callable[[str], TileTask],
              on_done: Callable[[TileTask, dict[str, np.ndarray]], None], window: int | None = None) -> None:
    """Run the tiles ``keys`` with at most ``window`` (default 2 per worker) in flight; a task is made
    (``make_task``: its shard read, for a remote cluster) only when it is submitted, so the client
    holds ``window`` shards at most. ``on_done`` is called in the client for each result as it
    arrives, in completion order."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    window = window or max(2, 2 * max(engine.workers, 1))
    queue = iter(keys)
    owner: dict[str, TileTask] = {}
    running = as_completed()

    def submit_next() -> None:
        key = next(queue, None)
        if key is not None:
            task = make_task(key)
            owner[task.key] = task
            running.add(engine.client.submit(train_tile, task, key=task.key))

    for _ in range(window):
        submit_next()
    for future in running:
        task = owner.pop(future.key)
        try:
            result = future.result()
        except TileFailed as exc:
            raise TileError(exc) from None
        except KilledWorker as exc:
            raise ClusterError(engine.address, f"tile {tile_key(task.index)}: every worker that took it died "
                                               f"({exc}); a tile may need more memory than a worker has") from None
        except ImportError as exc:
            raise ClusterError(engine.address, f"a worker cannot import abhm ({exc}): install the same abhm "
                                               "(and constraints.txt) on every worker machine") from None
        except (OSError, TimeoutError) as exc:
            raise ClusterError(engine.address, f"lost the Dask scheduler during tile {tile_key(task.index)} "
                                               f"({exc.__class__.__name__}: {exc})") from None
        future.release()
        on_done(task, result)
        submit_next()
