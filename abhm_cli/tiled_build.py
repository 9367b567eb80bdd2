"""``abhm build --tile-size``: ingest into per-tile shards, train the tiles on Dask, write one tiled model.

1. **Ingest** streams the scans (time window, trajectory and keyframes applied, as ``pipeline.build``
   reads them) through the sampler in batches and routes each batch's samples into per-tile shard
   files (``shards.ShardWriter``): memory is one batch plus a few numbers per scan (the hold-out, the
   occupied fraction and ``poses.tum`` need them), whatever the log's length. ``--tile-size auto``
   first streams the log once more to count samples per 2.5 m cell.
2. **Hold-out**: the same ``holdout_blocks`` as an untiled build, over the scans with valid beams.
3. **Train**: one ``distributed.TileTask`` per tile with samples, on the engine
   (``distributed.connect``). Each finished tile is written to ``DIR/tiles/results/<key>.npz``
   and recorded in ``DIR/tiles/manifest.json`` (the build's checkpoint) at once, so ``--resume``
   after a kill of the client retrains only the tiles not recorded.
4. **Assemble** ``DIR/model.npz`` tile by tile (``formats.tiled_model_npz``) and ``DIR/poses.tum``,
   committed together (``atomic.OutputSet``); then ``DIR/tiles`` is removed (``keep_tiles`` keeps it).

The build directory is locked for the run (``locking.directory_lock``), as for an untiled build.
This module sits beside ``pipeline`` (cli -> tiled_build -> pipeline -> model / formats). Over 400
lines: it is the one orchestrator of a tiled build (ingest, hold-out, the tiles' run with its resume
record, assembly, the plan ``inspect`` shows), as ``pipeline`` is of an untiled one; the tiles' own
machinery is in tiles.py, shards.py, distributed.py and tiled_model.py.

Decisions where issue 11 is silent (also in README "Large maps" and formats/model-npz.md):

- The grid is anchored at (0, 0), not at the data, so tiles of different sessions would coincide;
  a tile is trained when its region (core + margin) holds a sample.
- Margin: twice the kernel radius by default, at least the radius; blend half-width margin / 2.
- Each tile trains as a standalone model with the build's train settings; with ``train.iterations``
  null its step count is the untiled rule applied to its own samples (``train.auto_iterations``).
- Hinges of a tile: ``plan_hinges`` over its own samples (data placement: where they are; the
  bounding-box placements: their extent plus ``model.bounds_margin``, clipped to its region).
- Every tile's bias is the occupied fraction of all training samples (the untiled model's), so the
  tiles agree on unobserved space; a grid tile never trained answers what a tile answers there.
- Queries are the mixture of the tiles' predictive distributions under the blending weights.
- The hold-out is drawn exactly as in an untiled build (same scans) and applied inside the tasks.
- An embedded cluster gets shard paths, a remote one the shard bytes; two tasks per worker in flight.
- Torch threads per task: ``train.threads``, else 1 (one per Dask thread); no batch-preparing thread.
- Unreachable scheduler: exit code 1 (``ClusterError``), checked before the logs are hashed or read;
  a malformed address, or one this installation cannot use (tls:// without certificates, ucx://),
  is a settings error (2); Ctrl-C keeps the finished tiles (130).
- ``--resume`` continues with the stored settings; only how the build runs may change
  (``TILED_RESUMABLE``). It reuses the shards and every tile whose result is recorded, after
  reading all of DIR/tiles strictly (``formats.tiled_state``; ``_check_state``): a damaged
  manifest is exit 3 naming it (it is the record of what is sound); a damaged result is trained
  again, and a damaged shard, held-out file or poses file makes the ingest again (deterministic,
  so the finished tiles stay), each with a warning naming the file. A resume with nothing left to
  train starts no cluster.
- A fresh build that fails leaves the directory as it found it, unless its message says to continue
  with --resume (``StateKept``: Ctrl-C, a cluster lost after a tile finished, a full disk at the end).
- ``auto``: the largest of AUTO_SIZES whose densest tile fits memory_budget() / workers, has at most
  AUTO_MAX_HINGES hinges and gives every worker a tile; one extra pass over the log.
"""

from __future__ import annotations

import hashlib
import json
import time
from contextlib import ExitStack, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli import __version__, interrupts
from abhm_cli.atomic import OutputSet, atomic_open
from abhm_cli.config import Settings, dump_yaml, parse_holdout
from abhm_cli.config_tiles import default_margin
from abhm_cli.distributed import (RUN_INFO, Engine, TileTask, connect, default_workers, engine_of, run_tiles)
from abhm_cli.errors import AbhmError, ClusterError, InputError, OutputError, UsageError
from abhm_cli.formats.tiled_model_npz import MAX_TILES, tile_view, write_tiled_model
from abhm_cli.formats.tiled_state import (HELD_FILE, MANIFEST, MANIFEST_VERSION, RESULTS, SHARDS, TILE_POSES, Manifest,
                                          ResultExpectation, check_poses, copy_poses, file_record, read_held_out,
                                          read_tile_result, remove_files, remove_state, write_held_out,
                                          write_tile_result)
from abhm_cli.limits import format_bytes, memory_budget, require_memory
from abhm_cli.model.abhm import gauss_hermite_sigmoid
from abhm_cli.model.priors import derive_priors
from abhm_cli.observation import ObservationRecord
from abhm_cli.inputs import (POINTS, InputFile, ReadScope, check_holdout, describe_inputs, labelled_point_files,
                             read_scans, scope_of, sha256_of)
from abhm_cli.pipeline import (BUILD_FILES, CONFIG_FILE, MODEL_FILE, POSES_FILE, STATE_FILE, check_same_inputs,
                               locked_build, own_files, resume_settings)
from abhm_cli.progress import CountProgress
from abhm_cli.samples import SampleStats, build_samples, count_free, holdout_blocks, prefetched_batches
from abhm_cli.scan import Beams
from abhm_cli.shards import ShardError, ShardRecord, ShardWriter, TileCounts, read_shard
from abhm_cli.tiles import (AUTO_SIZES, Bounds, DensityHistogram, TileGrid, TileIndex, auto_tile_size, hinges_in,
                            parse_tile_key, tile_key, tile_memory, tile_seed)
from abhm_cli.train import HISTORY_EVERY, auto_iterations
from abhm_cli.trajectory import PoseRecord

TILES_DIR = "tiles"
INGEST_BATCH = 2048
# What --resume of a tiled build may change: how the build runs, never what it computes. They are
# also left out of the fingerprint a finished tile is recorded with.
# What --resume may change: how the tiles run, and what only the assembly reads (the frame of CARMEN /
# CSV logs and the map settings). The observation resolution is not among them: the tiles record it.
TILED_RESUMABLE = ("train.threads", "train.checkpoint_every", "tiles.scheduler", "tiles.workers",
                   "tiles.connect_timeout", "input.frame_id", "map.occupied_thresh", "map.free_thresh",
                   "map.min_observed_fraction", "map.max_variance")


class StateKept:
    """Mixin of the errors after which a fresh tiled build keeps DIR/tiles: their message says to
    continue with --resume (any other failure leaves the directory as the build found it)."""


class TilesInterrupted(StateKept, AbhmError):
    """Ctrl-C during the tiles: finished tiles are kept for ``--resume`` (exit code 130)."""

    exit_code = 130


class KeptClusterError(StateKept, ClusterError):
    """The cluster was lost after some tiles finished: they are kept."""


class KeptOutputError(StateKept, OutputError):
    """The model could not be written (a full disk): the finished tiles are kept."""


@dataclass
class TiledBuildResult:
    out_dir: Path
    model_path: Path
    grid: TileGrid
    tiles: int
    trained: int
    reused: int
    samples: int
    train_samples: int
    held_out_scans: int
    hinges: int
    seconds: float
    train_seconds: float
    ingest_seconds: float
    sample_stats: SampleStats
    workers: int
    address: str
    auto: str = ""
    tile_seconds: list[float] = field(default_factory=list)
    peak_rss: list[int] = field(default_factory=list)
    poses_written: int = 0
    frame_id: str = ""
    observation: dict[str, Any] = field(default_factory=dict)   # the record's summary, as in the model
    warnings: list[str] = field(default_factory=list)           # what a resume found damaged and made again

    def summary(self) -> dict[str, Any]:
        """What ``build --tile-size ... --json`` prints (the untiled ``BuildResult.summary`` keys
        where they mean the same, plus the tiles')."""
        return {"model": str(self.model_path), "out_dir": str(self.out_dir), "frame_id": self.frame_id,
                "samples": self.samples, "train_samples": self.train_samples,
                "held_out_scans": self.held_out_scans, "hinges": self.hinges,
                "training_seconds": round(self.train_seconds, 3), "seconds": round(self.seconds, 3),
                "ingest_seconds": round(self.ingest_seconds, 3), "observation": self.observation,
                "poses_written": self.poses_written, "input": self.sample_stats.to_dict(),
                "warnings": [*self.sample_stats.warnings, *self.warnings],
                "tiles": {"count": self.tiles, "size": self.grid.size, "margin": self.grid.margin,
                          "trained": self.trained, "reused": self.reused, "workers": self.workers,
                          "address": self.address, "auto": self.auto,
                          "tile_seconds": [round(t, 3) for t in self.tile_seconds]}}


# -- settings -------------------------------------------------------------------------------------
def kernel_radius(settings: Settings) -> float:
    """The largest truncation radius of any hinge (open-space hinges; ``model.build.make_model``)."""
    priors = derive_priors(settings.model.priors, settings.model.hinge_spacing)
    return settings.model.cutoff * max([priors.lengthscale, *settings.model.aggregation_lengthscales])


def tile_margin(settings: Settings) -> float:
    """``tiles.margin`` or twice the kernel radius (``Settings.validate`` checked it reaches the radius)."""
    return settings.tiles.margin if settings.tiles.margin is not None else default_margin(kernel_radius(settings))


def _fingerprint(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def _model_settings(settings: Settings) -> dict[str, Any]:
    out = settings.to_dict()
    for dotted in TILED_RESUMABLE:
        section, key = dotted.split(".")
        out[section].pop(key, None)
    return out


def _ingest_settings(settings: Settings) -> dict[str, Any]:
    return {k: settings.to_dict()[k] for k in ("input", "ros", "samples", "keyframes")}


# -- ingest ---------------------------------------------------------------------------------------
class ScanTally:
    """Per scan with samples: its index, its labelled samples and how many are occupied (8 bytes each
    a scan): the hold-out draws over these scans, the occupied fraction counts what stays."""

    def __init__(self) -> None:
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, scans: np.ndarray, samples: np.ndarray, occupied: np.ndarray) -> None:
        self._parts.append((scans.astype(np.int64), samples.astype(np.int64), occupied.astype(np.int64)))

    def add_beams(self, beams: Beams, offset: int) -> None:
        scan = beams.scan.astype(np.int64)
        if not scan.size:
            return
        n = int(scan.max()) + 1
        _, count = beams.free_lengths()
        hits = np.bincount(scan[beams.hit], minlength=n)
        free = np.bincount(scan, weights=count.astype(np.float64), minlength=n).astype(np.int64)
        present = np.bincount(scan, minlength=n) > 0
        index = np.flatnonzero(present)
        self.add(index + offset, hits[index] + free[index], hits[index])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._parts:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
        scans, samples, occupied = (np.concatenate(p) for p in zip(*self._parts))
        # A labelled-point file may share scan numbers across its groups: one entry per scan.
        unique, inverse = np.unique(scans, return_inverse=True)
        return unique, np.bincount(inverse, samples, unique.size).astype(np.int64), \
            np.bincount(inverse, occupied, unique.size).astype(np.int64)


def _stream(inputs: list[InputFile], settings: Settings, stats: SampleStats, sink: ShardWriter | DensityHistogram,
            scope: ReadScope, poses: PoseRecord | None = None) -> ScanTally:
    """Every sample of the inputs into ``sink`` (a ShardWriter or a DensityHistogram), batch by batch."""
    tally = ScanTally()
    scan_inputs = [i for i in inputs if i.format != POINTS]
    if scan_inputs:
        scans = read_scans(scan_inputs, settings, stats, poses, scope)
        for batch in prefetched_batches(scans, INGEST_BATCH, depth=2):
            offset = batch[0].index
            for k, scan in enumerate(batch):
                scan.index = k                      # build_samples counts each batch from 0
            part = build_samples(iter(batch), settings.samples, stats)
            count_free(part, stats)
            beams = part.beams
            assert beams is not None
            if isinstance(sink, ShardWriter):
                sink.add_beams(beams, offset)
            else:
                _histogram_beams(sink, beams)
            tally.add_beams(beams, offset)
    for points in labelled_point_files(inputs, stats):
        if isinstance(sink, ShardWriter):
            sink.add_labelled(points)
        else:
            sink.add(points.xy, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        tally.add(points.scan, np.ones(len(points)), points.occupied)
    return tally


def _histogram_beams(histogram: DensityHistogram, beams: Beams) -> None:
    scan = beams.scan.astype(np.int64)
    origin = np.stack([beams.scan_x[scan], beams.scan_y[scan]], axis=1)
    direction = np.stack([beams.dx, beams.dy], axis=1).astype(np.float64)
    hit = beams.hit
    histogram.add(origin[hit] + beams.r[hit, None].astype(np.float64) * direction[hit], np.zeros((0, 2)),
                  np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    length, count = beams.free_lengths()
    keep = count > 0
    histogram.add(np.zeros((0, 2)), origin[keep], direction[keep], length[keep].astype(np.float64), count[keep])


def choose_size(inputs: list[InputFile], settings: Settings, scope: ReadScope, margin: float,
                workers: int) -> tuple[float, str]:
    """``--tile-size auto``: count samples per cell in one streaming pass, then ``auto_tile_size``."""
    histogram = DensityHistogram()
    _stream(inputs, settings, SampleStats(), histogram, scope)
    budget = memory_budget() // max(workers, 1)
    choice = auto_tile_size(histogram, settings.model.hinge_spacing, margin, budget, workers)
    if choice is None:
        smallest = min(s for s in AUTO_SIZES if s >= margin)
        need = tile_memory(0, 0, hinges_in(smallest + 2 * margin, settings.model.hinge_spacing))
        require_memory(max(need, budget + 1), f"the densest {smallest:g} m tile", "give --tile-size a smaller size, "
                       "fewer --workers or a larger ABHM_MEMORY_LIMIT")
        raise UsageError("--tile-size auto", "no tile size fits")   # require_memory raised already
    return choice.size, (f"auto: {choice.size:g} m ({choice.reason}; worst tile about "
                         f"{format_bytes(choice.worst_memory)}, {choice.tiles} tiles)")


@dataclass
class Ingest:
    counts: dict[TileIndex, TileCounts]
    records: dict[TileIndex, ShardRecord]   # each shard's size, CRC-32 and counts
    scans: np.ndarray          # scans with samples
    scan_samples: np.ndarray   # labelled samples of each
    scan_occupied: np.ndarray  # of which occupied
    data_bounds: Bounds | None
    stats: SampleStats
    seconds: float


def ingest(inputs: list[InputFile], settings: Settings, grid: TileGrid, shard_dir: Path,
           scope: ReadScope | None = None, poses: PoseRecord | None = None) -> Ingest:
    started = time.monotonic()
    remove_files(shard_dir, SHARDS)   # the shards of an earlier ingest (appended to otherwise), never other files
    writer = ShardWriter(shard_dir, grid)
    stats = SampleStats()
    tally = _stream(inputs, settings, stats, writer, scope if scope is not None else scope_of(inputs, settings), poses)
    scans, samples, occupied = tally.arrays()
    return Ingest(writer.counts, writer.records(), scans, samples, occupied,
                  None if writer.extent.empty else writer.extent.bounds(), stats, time.monotonic() - started)


# -- the build ------------------------------------------------------------------------------------
def _remove_build(out_dir: Path) -> None:
    """An earlier build's own files, never anything else in the directory (nor in DIR/tiles)."""
    remove_state(out_dir / TILES_DIR)
    for name in BUILD_FILES:
        (out_dir / name).unlink(missing_ok=True)


def build_tiled(paths: list[Path], out_dir: Path, settings: Settings, *, force: bool = False, resume: bool = False,
                progress: bool | None = None, client: Any = None, keep_tiles: bool = False) -> TiledBuildResult:
    """The tiled build into ``out_dir``; ``client``: a ``distributed.Client`` to use instead of
    ``settings.tiles``'s; ``keep_tiles``: leave ``DIR/tiles`` (shards, results, manifest) after success.

    Locked and cleaned up as ``pipeline.build``: a fresh build that fails leaves the directory as it
    found it (less an older build's files, with --force); an interrupted one, or one whose cluster
    was lost after a tile finished, keeps its settings and finished tiles for ``--resume``, which
    reads them strictly (``formats.tiled_state``): a damaged result is trained again, damaged
    shards, held-out scans or poses are made again from the inputs (each with a warning), a
    damaged manifest is exit 3.
    """
    return locked_build(out_dir, settings, force=force, resume=resume, own=(*BUILD_FILES, TILES_DIR),
                        body=lambda: _build(paths, out_dir, settings, force=force, resume=resume, progress=progress,
                                            client=client, keep_tiles=keep_tiles))


class _Cluster:
    """The engine, started on first use: a resume with nothing left to train starts none."""

    def __init__(self, settings: Settings, client: Any, stack: ExitStack) -> None:
        self._tiles, self._client, self._stack = settings.tiles, client, stack
        self.engine: Engine | None = None

    def get(self) -> Engine:
        if self.engine is None:
            self.engine = self._stack.enter_context(
                nullcontext(engine_of(self._client)) if self._client is not None else connect(self._tiles))
        return self.engine


@dataclass
class _State:
    """What a resume found in DIR/tiles: the held-out scans (None: to be made again), the tiles
    to train, whether the ingest must be made again."""

    held: np.ndarray | None
    todo: list[str]
    reingest: bool


def _build(paths: list[Path], out_dir: Path, settings: Settings, *, force: bool, resume: bool, progress: bool | None,
           client: Any, keep_tiles: bool) -> TiledBuildResult:
    started = time.monotonic()
    tiles_dir = out_dir / TILES_DIR
    manifest_path = tiles_dir / MANIFEST
    manifest: Manifest | None = None
    warnings: list[str] = []
    if resume:
        if not manifest_path.exists():
            if (out_dir / MODEL_FILE).exists():
                raise UsageError(out_dir, "the tiled build finished (model.npz is complete): nothing to resume; "
                                          "start over with --force")
            raise UsageError(manifest_path, "missing: no tiled build to resume; start over with --force")
        settings = resume_settings(out_dir, settings, TILED_RESUMABLE)
        manifest = Manifest.load(manifest_path)
    elif not force and own_files(out_dir):
        if (out_dir / CONFIG_FILE).exists() and not (out_dir / MODEL_FILE).exists():
            raise UsageError(out_dir, "holds an unfinished build (no model.npz yet): continue it with --resume, "
                                      "or start over with --force")
        raise UsageError(out_dir, "output directory is not empty (use --force to overwrite, --resume to continue)")
    margin = tile_margin(settings)
    with ExitStack() as stack:
        cluster = _Cluster(settings, client, stack)
        state = _check_state(tiles_dir, manifest, settings, warnings) if manifest is not None else None
        if state is None or state.todo or state.reingest:
            cluster.get()   # before the logs are read: an unreachable scheduler fails at once
        inputs = describe_inputs(paths)
        scope = scope_of(inputs, settings)
        if manifest is not None:
            check_same_inputs(out_dir, inputs, scope)
            if manifest.data["ingest"] != _ingest_print(inputs, settings, margin):
                raise InputError(manifest_path, "corrupt tile manifest: made from other inputs or settings than "
                                                "build.json's; start over with --force")
        else:
            _remove_build(out_dir)  # --force: an older build's own files (the directory was checked above)
        try:
            if manifest is None:
                manifest = _ingest_phase(inputs, settings, scope, margin, cluster.get().workers, tiles_dir)
                with atomic_open(out_dir / CONFIG_FILE) as handle:
                    handle.write(dump_yaml(settings))
                record: dict[str, Any] = {"inputs": [i.to_dict() for i in inputs], "settings": settings.to_dict(),
                                          "tiled": True}
                if scope.poses is not None:
                    record["poses"] = {"path": str(scope.poses.path), "sha256": sha256_of(scope.poses.path)}
                with atomic_open(out_dir / STATE_FILE) as handle:
                    json.dump(record, handle, indent=2)
                held = read_held_out(tiles_dir / HELD_FILE, manifest.data["held"])
                state = _State(held, manifest.keys, False)
            elif state is not None and state.reingest:
                manifest = _reingest(inputs, settings, scope, margin, tiles_dir, manifest, warnings)
                state = _check_state(tiles_dir, manifest, settings, warnings)
            assert state is not None and state.held is not None and not state.reingest
            return _train_and_assemble(out_dir, manifest, settings, inputs, state.held, state.todo, cluster,
                                       resume=resume, progress=progress, keep_tiles=keep_tiles, started=started,
                                       warnings=warnings)
        except BaseException as exc:
            # Nothing half-written: a fresh build leaves the directory as it was, unless its message
            # says to continue with --resume.
            if not resume and not isinstance(exc, StateKept):
                _remove_build(out_dir)
            raise


def _ingest_print(inputs: list[InputFile], settings: Settings, margin: float) -> str:
    return _fingerprint({"inputs": [i.sha256 for i in inputs], "settings": _ingest_settings(settings),
                         "size": settings.tiles.size, "margin": margin, "holdout": settings.holdout.spec,
                         "seed": settings.train.seed})


def _model_print(data: dict[str, Any], settings: Settings, held: np.ndarray) -> str:
    """What a finished tile is recorded with: a result with another is not this build's."""
    return _fingerprint({"ingest": data["ingest"], "model": _model_settings(settings), "held": held.tolist(),
                         "fraction": data["occupied_fraction"]})


def _check_state(tiles_dir: Path, manifest: Manifest, settings: Settings, warnings: list[str]) -> _State:
    """Read every file of DIR/tiles a resume uses, strictly: a damaged finished tile is dropped
    (trained again), a damaged held-out file, poses file or shard of a tile to train means the
    ingest is made again. Each is a warning naming the file."""
    data = manifest.data
    held: np.ndarray | None = None
    try:
        held = read_held_out(tiles_dir / HELD_FILE, data["held"])
        check_poses(tiles_dir / TILE_POSES, data["poses_file"])
    except InputError as exc:
        warnings.append(f"{exc.line()}; the ingest is made again from the inputs")
        return _State(None, manifest.keys, True)
    model_print = _model_print(data, settings, held)
    grid = _grid(data)
    base = _common_meta(settings, data, [], held)
    todo: list[str] = []
    for key in manifest.keys:
        done = data["done"].get(key)
        if done is not None and done["fingerprint"] == model_print:
            try:
                read_tile_result(tiles_dir / RESULTS / f"{key}.npz", _expectation(key, data, grid, settings, base))
                continue
            except InputError as exc:
                warnings.append(f"{exc.line()}; tile {key} is trained again")
        elif done is not None:
            warnings.append(f"{manifest.path}: tile {key} was recorded by another build; it is trained again")
        data["done"].pop(key, None)
        todo.append(key)
    for key in todo:
        path = tiles_dir / SHARDS / f"{key}.shard"
        try:
            read_shard(path, manifest.shard_record(key), grid.region(parse_tile_key(key)))
        except OSError as exc:
            warnings.append(f"{InputError.from_os_error(path, exc).line()}; the shards are made again from the inputs")
            return _State(held, todo, True)
        except ShardError as exc:
            warnings.append(f"{path}: corrupt shard: {exc}; the shards are made again from the inputs")
            return _State(held, todo, True)
    return _State(held, todo, False)


def _reingest(inputs: list[InputFile], settings: Settings, scope: ReadScope, margin: float, tiles_dir: Path,
              old: Manifest, warnings: list[str]) -> Manifest:
    """The ingest made again into ``tiles_dir``, on the manifest's grid; its finished tiles stay
    when the new ingest is the one they were trained on (it is: the ingest is deterministic)."""
    new = _ingest_phase(inputs, settings, scope, margin, 0, tiles_dir, grid=_grid(old.data), auto=old.data["auto"])
    if new.ingest_record() == old.ingest_record():
        new.data["done"] = old.data["done"]
    elif old.data["done"]:
        warnings.append(f"{old.path}: the inputs make other shards than it records; every tile is trained again")
    new.save()
    return new


def _steps(settings: Settings, samples: int) -> int:
    """The steps the trainer takes for a tile of ``samples`` training samples (``train.Trainer``)."""
    if settings.train.iterations is not None:
        return settings.train.iterations
    return auto_iterations(samples, min(settings.train.batch_size, samples))


def _max_hinges(grid: TileGrid, settings: Settings) -> int:
    """More hinges than any placement puts in a tile's region: one a cell of the hinge spacing
    (and of the surface spacing) over it, with a cell to spare on each side."""
    side = grid.size + 2 * grid.margin
    count = (int(side / settings.model.hinge_spacing) + 3) ** 2
    if settings.model.surface_spacing > 0 and not settings.model.aggregation_lengthscales:
        count += (int(side / settings.model.surface_spacing) + 3) ** 2
    return count


def _expectation(key: str, data: dict[str, Any], grid: TileGrid, settings: Settings,
                 base: dict[str, Any]) -> ResultExpectation:
    done = data["done"][key]
    return ResultExpectation(base, done["samples"], done["occupied"], _steps(settings, done["samples"]),
                             grid.region(parse_tile_key(key)), _max_hinges(grid, settings),
                             settings.observation.resolution, HISTORY_EVERY, done["result"])


def _train_and_assemble(out_dir: Path, manifest: Manifest, settings: Settings, inputs: list[InputFile],
                        held: np.ndarray, todo: list[str], cluster: _Cluster, *, resume: bool, progress: bool | None,
                        keep_tiles: bool, started: float, warnings: list[str]) -> TiledBuildResult:
    tiles_dir = out_dir / TILES_DIR
    data = manifest.data
    grid = _grid(data)
    model_print = _model_print(data, settings, held)
    keys = manifest.keys
    results_dir = tiles_dir / RESULTS
    results_dir.mkdir(parents=True, exist_ok=True)
    # Largest first: the long tiles start early, so no worker waits alone on one at the end.
    todo = sorted(todo, key=lambda k: -data["tiles"][k]["points"] - data["tiles"][k]["free"])
    train_started = time.monotonic()
    bar = CountProgress(len(keys), enabled=progress)
    finished = [len(keys) - len(todo)]
    bar.update(finished[0])
    workers, address = 0, ""

    def done(task: TileTask, arrays: dict[str, np.ndarray]) -> None:
        key = tile_key(task.index)
        with interrupts.deferred():  # the result and its record land together
            write_tile_result(results_dir / f"{key}.npz", arrays)
            info = {k: float(arrays[k]) for k in RUN_INFO if k in arrays}
            data["done"][key] = {"fingerprint": model_print, **info, "samples": int(arrays["counts"][0]),
                                 "occupied": int(arrays["counts"][1]),
                                 "result": file_record(results_dir / f"{key}.npz")}
            manifest.save()
            finished[0] += 1   # counted with its record: a Ctrl-C held off above names it
        bar.update(finished[0])

    if todo:
        engine = cluster.get()
        workers, address = engine.workers, engine.address

        def make(key: str) -> TileTask:
            return _task(engine, tiles_dir, key, grid, settings, held, data["occupied_fraction"], model_print,
                         manifest.shard_record(key))

        try:
            run_tiles(engine, todo, make, done)
        except KeyboardInterrupt:
            raise TilesInterrupted(manifest.path, f"interrupted with {finished[0]} of {len(keys)} tiles done; "
                                                  "continue with --resume") from None
        except ClusterError as exc:
            if finished[0] == 0 and not resume:
                raise   # nothing to resume: the fresh build leaves the directory as it found it
            raise KeptClusterError(exc.path, f"{exc.message}; the {finished[0]} finished tiles are kept: continue "
                                             "with --resume") from None
        finally:
            bar.close()
    bar.close()
    train_seconds = time.monotonic() - train_started
    stats = SampleStats(**data["sample_stats"])
    model_path = out_dir / MODEL_FILE
    try:
        summary = _assemble(out_dir, manifest, keys, grid, settings, inputs, held, stats, train_seconds)
    except OutputError as exc:
        raise KeptOutputError(exc.path, f"{exc.message}; the finished tiles are kept: make room and continue with "
                                        "--resume") from None
    if not keep_tiles:
        remove_state(tiles_dir)
    return TiledBuildResult(out_dir, model_path, grid, len(keys), len(todo), len(keys) - len(todo),
                            stats.occupied_points + stats.free_points, summary["train_samples"], int(held.shape[0]),
                            summary["hinges"], time.monotonic() - started, train_seconds, float(data["ingest_seconds"]),
                            stats, workers, address, data["auto"],
                            [float(data["done"][k].get("train_seconds", 0.0)) for k in keys],
                            [int(data["done"][k].get("peak_rss", 0)) for k in keys], summary["poses"],
                            summary["frame_id"], summary["observation"], warnings)


def _grid(data: dict[str, Any]) -> TileGrid:
    g = data["grid"]
    return TileGrid(float(g["size"]), float(g["margin"]), (float(g["origin"][0]), float(g["origin"][1])))


def _ingest_phase(inputs: list[InputFile], settings: Settings, scope: ReadScope, margin: float, workers: int,
                  tiles_dir: Path, grid: TileGrid | None = None, auto: str = "") -> Manifest:
    """Shards, hold-out and poses of the inputs on ``grid`` (None: from the settings), recorded
    in a sealed manifest (saved)."""
    if grid is None:
        size = settings.tiles.size_metres()
        if size is None:
            size, auto = choose_size(inputs, settings, scope, margin, workers)
        grid = TileGrid(size, margin)
    tiles_dir.mkdir(parents=True, exist_ok=True)
    poses = PoseRecord()
    result = ingest(inputs, settings, grid, tiles_dir / SHARDS, scope, poses)
    if not result.counts:
        names = ", ".join(i.path.name for i in inputs)
        raise InputError(inputs[0].path if len(inputs) == 1 else names, f"no usable scans ({result.stats.summary()})")
    if len(result.counts) > MAX_TILES:
        raise UsageError("tiles.size", f"{grid.size:g} m tiles over these data make {len(result.counts)} tiles, more "
                                       f"than the {MAX_TILES} a model holds; use larger tiles")
    holdout = parse_holdout(settings.holdout.spec)
    held = np.zeros(0, dtype=np.int64)
    if holdout is not None:
        check_holdout(inputs, settings.holdout.spec, holdout[1], int(result.scans.shape[0]))
        held = holdout_blocks(result.scans, holdout[0], holdout[1], settings.train.seed)
    keep = ~np.isin(result.scans, held)
    train_samples = int(result.scan_samples[keep].sum())
    if train_samples == 0:
        raise UsageError("holdout.spec", f"{settings.holdout.spec!r} holds out every sample")
    held_record = write_held_out(tiles_dir / HELD_FILE, held)
    with atomic_open(tiles_dir / TILE_POSES) as handle:
        poses_written = poses.write(handle)
    manifest = Manifest(tiles_dir / MANIFEST, {
        "version": MANIFEST_VERSION, "inputs": [i.sha256 for i in inputs],
        "ingest": _ingest_print(inputs, settings, margin), "grid": grid.to_dict(), "auto": auto,
        "data_bounds": list(result.data_bounds or (0, 0, 0, 0)), "ingest_seconds": result.seconds,
        "sample_stats": result.stats.to_dict(), "poses": poses_written,
        "poses_file": file_record(tiles_dir / TILE_POSES), "held": held_record,
        # as in an untiled build: the occupied fraction of the training samples, each counted once
        "occupied_fraction": int(result.scan_occupied[keep].sum()) / train_samples,
        "tiles": {tile_key(k): c.to_dict() for k, c in sorted(result.counts.items())},
        "shards": {tile_key(k): {"bytes": r.bytes, "crc32": r.crc32} for k, r in sorted(result.records.items())},
        "done": {},
    })
    manifest.seal()
    manifest.save()
    return manifest


def _task(engine: Engine, tiles_dir: Path, key: str, grid: TileGrid, settings: Settings, held: np.ndarray,
          occupied_fraction: float, model_print: str, record: ShardRecord | None = None) -> TileTask:
    index = parse_tile_key(key)
    shard_path = tiles_dir / SHARDS / f"{key}.shard"
    # An embedded cluster shares this disk; a remote one gets the shard's bytes.
    try:
        shard: str | bytes = str(shard_path.resolve()) if engine.local else shard_path.read_bytes()
    except OSError as exc:
        raise InputError.from_os_error(shard_path, exc) from None
    return TileTask(index, shard, settings.to_dict(), tile_seed(settings.train.seed, index), grid.region(index),
                    occupied_fraction, held, _fingerprint({"model": model_print, "tile": key}), record, str(shard_path))


def _common_meta(settings: Settings, data: dict[str, Any], inputs: list[InputFile], held: np.ndarray) -> dict[str, Any]:
    """The metadata every tile of the map shares (``tiled_model_npz.tile_view`` makes a tile's of it)."""
    priors = derive_priors(settings.model.priors, settings.model.hinge_spacing)
    aggregated = bool(settings.model.aggregation_lengthscales)
    kernels = len(settings.model.aggregation_lengthscales) if aggregated else 1
    return {
        "abhm_version": __version__,
        "settings": settings.to_dict(),
        "priors": priors.to_dict(),
        "radius": kernel_radius(settings),
        "priors_spacing": settings.model.hinge_spacing,
        "data_bounds": data["data_bounds"],
        "inputs": [i.to_dict() for i in inputs],
        "seed": settings.train.seed,
        "holdout": {"spec": settings.holdout.spec, "scans": int(held.shape[0])},
        "model": {"kernels_per_hinge": kernels, "aggregated": aggregated,
                  "learn_positions": settings.model.learn_positions,
                  "learn_lengthscales": settings.model.learn_lengthscales and not aggregated},
    }


def _assemble(out_dir: Path, manifest: Manifest, keys: list[str], grid: TileGrid, settings: Settings,
              inputs: list[InputFile], held: np.ndarray, stats: SampleStats, train_seconds: float) -> dict[str, Any]:
    """Write ``model.npz`` from the tiles' results, one tile in memory at a time, and ``poses.tum``."""
    data = manifest.data
    tiles_dir = out_dir / TILES_DIR
    common = _common_meta(settings, data, inputs, held)
    tiles_meta: list[dict[str, Any]] = []
    hinges = train_samples = occupied = 0
    bounds: list[Bounds] = []
    bias: tuple[float, float] | None = None
    observed: list[np.ndarray] = []   # each tile's record (runs); joined into the map's below
    with OutputSet():  # the model and the poses used appear together
        with write_tiled_model(out_dir / MODEL_FILE) as writer:
            for key in keys:
                done = data["done"][key]
                if done["samples"] == 0:
                    continue                            # every sample of the tile was held out
                arrays = read_tile_result(tiles_dir / RESULTS / f"{key}.npz",
                                          _expectation(key, data, grid, settings, common))
                index = parse_tile_key(key)
                hb = [float(v) for v in arrays["hinge_bounds"]]
                entry = {"key": key, "index": list(index), "hinges": int(arrays["position_mean"].shape[0]),
                         "surface_hinges": int(arrays["surface_hinges"]), "steps": int(arrays["steps"]),
                         "hinge_bounds": hb, "samples": done["samples"], "occupied": done["occupied"],
                         "shard": data["tiles"][key], "seed": tile_seed(settings.train.seed, index),
                         "seconds": done.get("train_seconds"),
                         "final_elbo_per_point": float(arrays["elbo"][-1, 1]) if len(arrays["elbo"]) else None}
                observed.append(arrays.pop("observed_runs"))
                writer.add_tile(key, arrays, tile_view(common, entry))
                bias = bias or (float(arrays["bias"][0]), float(arrays["bias"][1]))
                bounds.append((hb[0], hb[1], hb[2], hb[3]))
                hinges += entry["hinges"]
                train_samples += done["samples"]
                occupied += done["occupied"]
                tiles_meta.append(entry)
                del arrays
            if bias is None:
                raise UsageError("holdout.spec", f"{settings.holdout.spec!r} holds out every sample of every tile")
            writer.add("held_out_scans", held)
            record = ObservationRecord.union(settings.observation.resolution, observed)
            del observed
            writer.add("observed_runs", record.runs)
            # A grid tile never trained answers what a trained tile answers where no kernel reaches.
            empty_p, empty_v = (float(v[0]) for v in gauss_hermite_sigmoid(
                torch.tensor([bias[0]], dtype=torch.float64), torch.tensor([bias[1] ** 2], dtype=torch.float64)))
            meta = {
                **common,
                "frame_id": stats.frame_id or settings.input.frame_id,
                "observation": record.summary(),
                "bounds": [min(b[0] for b in bounds), min(b[1] for b in bounds), max(b[2] for b in bounds),
                           max(b[3] for b in bounds)],
                "model": {**common["model"], "hinges": hinges},
                "training": {"steps": max(t["steps"] for t in tiles_meta),
                             "tile_steps_total": sum(t["steps"] for t in tiles_meta),
                             "seconds": round(train_seconds, 3),
                             "tile_seconds_total": round(sum(float(t["seconds"] or 0) for t in tiles_meta), 3),
                             "ingest_seconds": round(float(data["ingest_seconds"]), 3),
                             "resumed_from": None, "samples": stats.occupied_points + stats.free_points,
                             "train_samples": train_samples, "occupied": occupied, "free": train_samples - occupied,
                             "occupied_fraction": data["occupied_fraction"],
                             "final_elbo_per_point": None, "sample_stats": stats.to_dict()},
                "tiles": {**grid.to_dict(), "tiles": tiles_meta, "auto": data.get("auto", ""),
                          "empty": {"occupancy": empty_p, "variance": empty_v,
                                    "rule": "E and Var of sigmoid(f), f ~ N(bias mean, bias std^2): a tile's answer "
                                            "where none of its kernels reaches"},
                          "weights": "products of per-axis quintic smootherstep ramps over [edge - blend, "
                                     "edge + blend]; mixture of tiles"},
            }
            writer.finish(meta)
        with atomic_open(out_dir / POSES_FILE, "wb") as handle:
            copy_poses(tiles_dir / TILE_POSES, handle, data["poses_file"])
    return {"hinges": hinges, "train_samples": train_samples, "poses": int(data["poses"]),
            "frame_id": meta["frame_id"], "observation": meta["observation"]}


# -- inspect ------------------------------------------------------------------------------------------
def plan(paths: list[Path], settings: Settings) -> dict[str, Any]:
    """The tiles a build would make and the samples in each (nothing written)."""
    settings.validate()
    inputs = describe_inputs(paths)
    scope = scope_of(inputs, settings)
    margin = tile_margin(settings)
    workers = settings.tiles.workers or default_workers()
    auto = ""
    size = settings.tiles.size_metres()
    if size is None:
        size, auto = choose_size(inputs, settings, scope, margin, workers)
    grid = TileGrid(size, margin)
    writer = ShardWriter(None, grid)
    stats = SampleStats()
    _stream(inputs, settings, stats, writer, scope)
    tiles: list[dict[str, Any]] = []
    hinges = hinges_in(size + 2 * margin, settings.model.hinge_spacing)
    for index, counts in sorted(writer.counts.items(), key=lambda kv: kv[0][::-1]):
        tiles.append({"key": tile_key(index), "core": list(grid.core(index)), **counts.to_dict(),
                      "samples": counts.samples,
                      "memory_estimate": tile_memory(counts.points, counts.segments, hinges)})
    return {**grid.to_dict(), "auto": auto, "tiles": tiles, "count": len(tiles),
            "samples": int(sum(t["samples"] for t in tiles)), "scans_skipped": dict(stats.scans_skipped),
            "data_bounds": None if writer.extent.empty else list(writer.extent.bounds())}


def format_plan(report: dict[str, Any]) -> str:
    lines = [f"tiles: {report['count']} of {report['size']:g} m (margin {report['margin']:g} m, blend "
             f"{report['blend']:g} m), {report['samples']} samples counted with their margins"]
    if report["auto"]:
        lines.append(f"  {report['auto']}")
    for name, count in report["scans_skipped"].items():
        lines.append(f"  scans dropped: {name} {count}")
    for t in report["tiles"]:
        x0, y0, x1, y1 = t["core"]
        lines.append(f"  {t['key']:>8}  [{x0:g},{y0:g}]..[{x1:g},{y1:g}]  samples {t['samples']} "
                     f"({t['occupied']} occupied, {t['free']} free in {t['segments']} segments)  "
                     f"~{format_bytes(t['memory_estimate'])}")
    return "\n".join(lines) + "\n"
