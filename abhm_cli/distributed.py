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
batch-preparing thread (``TILE_PREFETCH``: a Dask worker is one core's worth of work). A worker
reads its shard strictly (``shards.read_shard`` against the size, CRC and counts the ingest
recorded) and reports a damaged one as ``ShardDamaged``, bad input naming the file.

What can go wrong with a cluster is one error line, never a hang or a traceback:

- before connecting, an address this installation cannot use (``tls://`` without Dask's TLS
  certificates, ``ucx://`` without distributed-ucxx) is a usage error (``check_address``), and a
  scheduler must answer Dask's handshake within ``tiles.connect_timeout`` (``probe``: a port that
  accepts connections and says nothing would otherwise hold ``distributed.Client`` forever);
- an embedded cluster checks the open-file limit first (``check_open_files``), and its workers
  never take SIGINT or SIGHUP (``WORKER_BLOCKED``): Ctrl-C reaches the whole process group, the
  build stops its own workers, and a worker would print a traceback;
- mid-build, a lost scheduler, a cancelled task or a cluster without a worker for longer than
  ``Engine.grace`` is a ClusterError (``run_tiles``' watch), and Dask's own log records (which
  carry tracebacks) are silenced while the build runs (``_quiet_logs``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import resource
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli.config import Settings
from abhm_cli.config_tiles import TileSettings
from abhm_cli.errors import EXIT_FAILURE, AbhmError, ClusterError, InputError, UsageError
from abhm_cli.model.abhm import posterior_arrays
from abhm_cli.model.build import hinge_bounds, make_model, plan_hinges
from abhm_cli.observation import observe_samples
from abhm_cli.scan import Samples
from abhm_cli.shards import ShardError, ShardRecord, read_shard, shard_samples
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


class ShardDamaged(Exception):
    """A shard that is not what the ingest wrote (``shards.read_shard``), seen by the worker. Plain
    arguments, as ``TileFailed``."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(name, message)
        self.name, self.message = name, message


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
    shard_record: ShardRecord | None = None   # the shard's size, CRC-32 and counts, as the ingest recorded them
    shard_name: str = ""                # the shard's path on the client, for messages

    @property
    def key(self) -> str:
        return f"abhm-tile-{tile_key(self.index)}-{self.fingerprint[:16]}"


def train_tile(task: TileTask) -> dict[str, np.ndarray]:
    """The task: shard -> Samples (held-out scans removed) -> ``fit_tile``, plus the observation
    record of the tile's samples (``observed_runs``: the cells its beams, clipped to its region,
    observed; the client joins the tiles' records into the map's). A tile left without samples by
    the hold-out returns only its counts."""
    name = task.shard_name or f"the shard of tile {tile_key(task.index)}"
    try:
        points, segments = read_shard(task.shard, task.shard_record, task.region)
    except ShardError as exc:
        raise ShardDamaged(name, f"corrupt shard: {exc}") from None
    except OSError as exc:
        raise ShardDamaged(name, InputError.from_os_error(name, exc).message) from None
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
    except OSError as exc:   # the worker's own disk (its temporary directory): not the client's connection
        raise TileFailed(tile_key(task.index), f"the worker failed: {exc}", EXIT_FAILURE) from None
    arrays["counts"] = counts
    arrays["train_seconds"] = np.array(time.monotonic() - started)
    arrays["peak_rss"] = np.array(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, dtype=np.int64)
    return arrays


# -- clusters --------------------------------------------------------------------------------------
# How long the build waits, mid-build, for a cluster without a worker to get one back before it
# gives up (the finished tiles are kept): an embedded cluster's nannies restart a dead worker in
# seconds, so its wait is at least this; a remote one waits tiles.connect_timeout.
EMBEDDED_WORKER_GRACE = 60.0
# Open files the client needs for an embedded cluster: its own, and per worker the nanny's pipes,
# queues and connections (measured: 45 with 2 workers).
EMBEDDED_FILES = (32, 12)
# Signals the embedded workers never take: the terminal sends Ctrl-C (and a hang-up) to the whole
# process group, and the build itself stops its workers; a worker would otherwise print a traceback.
# (Not SIGTERM: the nanny stops a worker with it.)
WORKER_BLOCKED = {signal.SIGINT, signal.SIGHUP}
POLL_SECONDS = 0.1
WATCH_SECONDS = 1.0


@dataclass
class Engine:
    client: Any                      # distributed.Client
    local: bool                      # an embedded LocalCluster: workers share this machine's disk
    workers: int
    address: str
    grace: float = EMBEDDED_WORKER_GRACE   # how long a cluster may have no worker mid-build


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def warm_worker() -> int:
    """Run on every worker when the build connects: the imports and torch's first operations (about
    a second) would otherwise land in the first tile's time."""
    import abhm_cli.train  # noqa: F401

    torch.zeros(8).exp_().sum()
    return os.getpid()


def _warm(client: Any, address: str) -> None:
    try:
        client.run(warm_worker)
    except ImportError as exc:
        raise ClusterError(address, f"a worker cannot import abhm ({exc}): install the same abhm (and "
                                    "constraints.txt) on every worker machine") from None


@contextmanager
def _quiet_logs() -> Iterator[None]:
    """Dask's and tornado's loggers silenced for the build: what goes wrong reaches the user as one
    error line (their ERROR records carry tracebacks, e.g. when the scheduler goes away)."""
    names = [n for n in logging.root.manager.loggerDict if n.split(".")[0] in ("distributed", "tornado")]
    loggers = [logging.getLogger(n) for n in {"distributed", "tornado", *names}]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


@contextmanager
def _signals_blocked() -> Iterator[None]:
    """``WORKER_BLOCKED`` blocked in this thread for the block: the threads it starts (the cluster's
    event loop and the nannies' process starters) inherit the mask, and so does every worker process
    they start, restarts included; a signal that arrives meanwhile is delivered when it ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from multiprocessing import resource_tracker

    # Python < 3.13 unblocks SIGINT in the thread that first starts multiprocessing's resource
    # tracker (bpo-33613's workaround): start it now, so that no worker's start does.
    resource_tracker.ensure_running()
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, WORKER_BLOCKED)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def check_open_files(workers: int) -> None:
    """An embedded cluster of ``workers`` needs open files: raise the soft limit towards the hard
    one when it is too low, and refuse with one line when the hard limit is (a LocalCluster that
    runs out fails half-started with tracebacks)."""
    need = EMBEDDED_FILES[0] + EMBEDDED_FILES[1] * workers
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return
    if hard == resource.RLIM_INFINITY or hard >= need:
        resource.setrlimit(resource.RLIMIT_NOFILE, (need if hard == resource.RLIM_INFINITY else min(hard, 4 * need),
                                                    hard))
        return
    raise ClusterError(None, f"the open-file limit (ulimit -n) is {soft}, too low for an embedded Dask cluster of "
                             f"{workers} workers (it needs about {need}): raise it (ulimit -n {max(1024, need)}), "
                             "or use fewer --workers")


def check_address(address: str) -> None:
    """Refuse, before connecting, a scheduler address this installation cannot use: a scheme whose
    Dask backend is missing (``ucx://`` without distributed-ucxx), or ``tls://`` without the TLS
    certificates in Dask's configuration. A usage error (exit code 2) naming the address."""
    import importlib.util

    from distributed.comm import registry
    from distributed.security import Security

    scheme = address.split("://", 1)[0]
    if scheme == "ucx" and importlib.util.find_spec("distributed_ucxx") is None:
        raise UsageError(address, "a ucx:// scheduler needs Dask's UCX support (the distributed-ucxx package), which "
                                  "is not installed; use a tcp:// address")
    try:
        registry.get_backend(scheme).get_connector()
    except (ValueError, TypeError, ImportError, NotImplementedError) as exc:
        raise UsageError(address, f"Dask cannot connect to a {scheme}:// address in this installation ({exc}); use a "
                                  "tcp:// address") from None
    if scheme == "tls" and Security().get_connection_args("client").get("ssl_context") is None:
        raise UsageError(address, "a tls:// scheduler needs Dask's TLS certificates, which are not configured: set "
                                  "distributed.comm.tls.ca-file, distributed.comm.tls.client.cert and "
                                  "distributed.comm.tls.client.key in the Dask configuration (or the "
                                  "DASK_DISTRIBUTED__COMM__TLS__... variables), or use a tcp:// address")


def probe(address: str, timeout: float) -> None:
    """One connection to ``address`` and Dask's handshake over it, both within ``timeout``
    (``distributed.Client`` bounds the connection but not the handshake: a port that accepts
    connections and says nothing would hold it forever). ClusterError (exit code 1) otherwise."""
    import asyncio

    from distributed.comm import connect as comm_connect
    from distributed.security import Security

    args = Security().get_connection_args("client")
    outcome: list[BaseException | None] = []

    async def handshake() -> None:
        comm = await asyncio.wait_for(comm_connect(address, timeout=timeout, **args), timeout)
        await comm.close()

    def run() -> None:
        try:
            asyncio.run(handshake())
            outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 -- handed to the caller's thread
            outcome.append(exc)

    thread = threading.Thread(target=run, name="abhm-scheduler-probe", daemon=True)
    thread.start()
    thread.join(timeout + 5)
    error = outcome[0] if outcome else TimeoutError()
    if error is None:
        return
    if isinstance(error, (TimeoutError, asyncio.TimeoutError)) and _accepts_connections(address):
        raise ClusterError(address, f"accepts connections but did not answer as a Dask scheduler within {timeout:g} "
                                    "s: is it one?")
    if isinstance(error, (OSError, TimeoutError, asyncio.TimeoutError, ValueError)):
        reason = str(error) or error.__class__.__name__
        raise ClusterError(address, f"cannot reach the Dask scheduler within {timeout:g} s ({reason})")
    raise error


def _reason(exc: BaseException) -> str:
    """An exception as a short reason: Dask's comm errors say which connection object first."""
    text = str(exc)
    if text.startswith("in <") and ">: " in text:
        text = text.split(">: ", 1)[1]
    return f"{exc.__class__.__name__}: {text}" if text else exc.__class__.__name__


def _accepts_connections(address: str) -> bool:
    """Whether a TCP connection to the host and port of ``address`` succeeds at once."""
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        host, port = parse_host_port(parse_address(address)[1])
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except (OSError, ValueError, TypeError):
        return False


@contextmanager
def connect(settings: TileSettings) -> Iterator[Engine]:
    """A client of the scheduler at ``settings.scheduler``, or of an embedded LocalCluster."""
    from distributed import Client, LocalCluster

    with _quiet_logs(), ExitStack() as stack:
        if settings.scheduler:
            check_address(settings.scheduler)
            probe(settings.scheduler, settings.connect_timeout)
            try:
                client = Client(settings.scheduler, timeout=settings.connect_timeout)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ClusterError(settings.scheduler, f"cannot reach the Dask scheduler within "
                                                       f"{settings.connect_timeout:g} s ({exc})") from None
            stack.callback(client.close)
            try:
                client.wait_for_workers(1, timeout=settings.connect_timeout)
            except (OSError, TimeoutError) as exc:
                raise ClusterError(settings.scheduler, f"the Dask scheduler has no workers after "
                                                       f"{settings.connect_timeout:g} s ({exc.__class__.__name__}); "
                                                       "start some with `dask worker ADDRESS --nworkers 1 --nthreads 1`"
                                   ) from None
            workers = len(client.scheduler_info().get("workers", {}))
            grace = settings.connect_timeout
        else:
            workers = settings.workers or default_workers()
            check_open_files(workers)
            with _signals_blocked():
                # config: each worker's nanny applies it to every worker process it starts, restarts included
                try:
                    # No dashboard; the scheduler's HTTP server (health routes) on a free loopback
                    # port, not 0.0.0.0:8787 (a second build on the machine would warn about it).
                    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           dashboard_address=None, silence_logs=logging.CRITICAL,
                                           scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                           config=EMBEDDED_WORKER_CONFIG)
                except Exception as exc:  # noqa: BLE001 -- whatever stopped it, one line
                    raise ClusterError(None, f"the embedded Dask cluster of {workers} workers did not start "
                                             f"({exc.__class__.__name__}: {exc})") from None
                stack.callback(cluster.close)
                client = Client(cluster)
                stack.callback(client.close)
            grace = max(settings.connect_timeout, EMBEDDED_WORKER_GRACE)
        _warm(client, str(client.scheduler.address))
        yield Engine(client, not settings.scheduler, workers, str(client.scheduler.address), grace)


def engine_of(client: Any) -> Engine:
    """An Engine over a client the caller made (and closes), e.g. of a dask-jobqueue cluster. Its
    workers read shard paths only when the scheduler is on this machine."""
    address = str(client.scheduler.address)
    local = address.startswith(("inproc://", "tcp://127.", "tcp://localhost"))
    _warm(client, address)
    return Engine(client, local, len(client.scheduler_info().get("workers", {})), address)


class _WorkerWatch:
    """Notices a cluster left without a worker (every one died or left, and none came back) for
    longer than ``engine.grace``, and a client that lost its scheduler."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.checked = self.seen = time.monotonic()

    def check(self, task: TileTask | None) -> None:
        now = time.monotonic()
        if now - self.checked < WATCH_SECONDS:
            return
        self.checked = now
        where = f" during tile {tile_key(task.index)}" if task is not None else ""
        client = self.engine.client
        if getattr(client, "status", "running") not in ("running", "connecting"):
            raise ClusterError(self.engine.address, f"lost the Dask scheduler{where} (the client is {client.status})")
        try:
            workers = len(client.nthreads())
        except (OSError, TimeoutError) as exc:
            raise ClusterError(self.engine.address, f"lost the Dask scheduler{where} ({_reason(exc)})") from None
        if workers:
            self.seen = now
        elif now - self.seen > self.engine.grace:
            raise ClusterError(self.engine.address, f"every Dask worker left the cluster{where}, and none joined "
                                                    f"within {self.engine.grace:g} s")


def run_tiles(engine: Engine, keys: list[str], make_task: Callable[[str], TileTask],
              on_done: Callable[[TileTask, dict[str, np.ndarray]], None], window: int | None = None) -> None:
    """Run the tiles ``keys`` with at most ``window`` (default 2 per worker) in flight; a task is made
    (``make_task``: its shard read, for a remote cluster) only when it is submitted, so the client
    holds ``window`` shards at most. ``on_done`` is called in the client for each result as it
    arrives, in completion order. A cluster that loses its scheduler, or has no worker for longer
    than ``engine.grace``, is a ClusterError (never a hang); the tasks still in flight are cancelled."""
    from distributed import as_completed
    from distributed.client import FutureCancelledError
    from distributed.scheduler import KilledWorker

    window = window or max(2, 2 * max(engine.workers, 1))
    queue = iter(keys)
    owner: dict[str, TileTask] = {}
    running = as_completed()
    watch = _WorkerWatch(engine)

    def submit_next() -> None:
        key = next(queue, None)
        if key is not None:
            task = make_task(key)
            owner[task.key] = task
            running.add(engine.client.submit(train_tile, task, key=task.key))

    try:
        for _ in range(window):
            submit_next()
        while not running.is_empty():
            batch = running.next_batch(block=False)
            if not batch:
                watch.check(next(iter(owner.values()), None))
                time.sleep(POLL_SECONDS)
                continue
            for future in batch:
                task = owner.pop(future.key)
                _take(engine, future, task, on_done, FutureCancelledError, KilledWorker)
                submit_next()
    finally:
        if owner:
            try:
                engine.client.cancel(list(running.futures))
            except Exception:  # noqa: BLE001 -- a lost cluster cannot cancel; the client closes anyway
                pass


def _take(engine: Engine, future: Any, task: TileTask, on_done: Callable[[TileTask, dict[str, np.ndarray]], None],
          cancelled: type[BaseException], killed: type[BaseException]) -> None:
    """One finished task: its result to ``on_done``, or its failure as the error the user sees."""
    tile = tile_key(task.index)
    try:
        result = future.result()
    except TileFailed as exc:
        raise TileError(exc) from None
    except ShardDamaged as exc:
        raise InputError(exc.name, exc.message) from None
    except killed as exc:
        raise ClusterError(engine.address, f"tile {tile}: every worker that took it died ({exc}); a tile may need "
                                           "more memory than a worker has") from None
    except ImportError as exc:
        raise ClusterError(engine.address, f"a worker cannot import abhm ({exc}): install the same abhm "
                                           "(and constraints.txt) on every worker machine") from None
    except (cancelled, asyncio.CancelledError) as exc:
        raise ClusterError(engine.address, f"lost the Dask scheduler during tile {tile} (the task was cancelled: "
                                           f"{getattr(exc, 'reason', 'unknown reason')})") from None
    except (OSError, TimeoutError) as exc:
        raise ClusterError(engine.address, f"lost the Dask scheduler during tile {tile} ({_reason(exc)})") from None
    future.release()
    on_done(task, result)
