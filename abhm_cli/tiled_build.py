"""``abhm build --tile-size``: ingest into per-tile shards, train the tiles on Dask, write one tiled model.

1. **Ingest** streams the scans (keyframes applied) through the sampler in batches and routes each
   batch's samples into per-tile shard files (``shards.ShardWriter``): memory is one batch plus one
   byte-sized entry per scan (the scan list the hold-out needs), whatever the log's length.
   ``--tile-size auto`` first streams the log once more to count samples per 2.5 m cell.
2. **Hold-out**: the same ``holdout_blocks`` as an untiled build, over the scans with valid beams.
3. **Train**: one ``distributed.TileTask`` per tile with samples, on the engine
   (``distributed.connect``). Each finished tile is written to ``DIR/tiles/results/<key>.npz``
   and recorded in ``DIR/tiles/manifest.json`` (the build's checkpoint) at once, so ``--resume``
   after a kill of the client retrains only the tiles not recorded (shards are reused when the
   inputs and the ingest settings are unchanged).
4. **Assemble** ``DIR/model.npz`` tile by tile (``formats.tiled_model_npz``).

This module sits beside ``pipeline`` (cli -> tiled_build -> pipeline -> model / formats).

Decisions where issue 11 is silent (also in README "Large maps" and formats/model-npz.md):

- The grid is anchored at (0, 0), not at the data, so tiles of different sessions would coincide;
  a tile is trained when its region (core + margin) holds a sample.
- Margin: twice the kernel radius by default, at least the radius; blend half-width margin / 2.
- Each tile trains with the build's full train settings (steps, batch) as a standalone model: the
  SVI work grows with the number of tiles (Intel at 15 m: 11 tiles, about 11x the work).
- Hinges of a tile: its samples' extent plus ``model.bounds_margin``, clipped to its region (the
  untiled rule, per tile).
- Queries are the mixture of the tiles' predictive distributions under the blending weights; a
  grid tile never trained answers the prior (E, Var of sigmoid(f), f ~ N(weight_mean, weight_var)).
- The hold-out is drawn exactly as in an untiled build (same scans) and applied inside the tasks.
- An embedded cluster gets shard paths, a remote one the shard bytes; two tasks per worker in flight.
- Torch threads per task: ``train.threads``, else 1 (one per Dask thread).
- Unreachable scheduler: exit code 1 (``ClusterError``), checked before the logs are hashed or read;
  a malformed address is a settings error (2); Ctrl-C keeps the finished tiles (130).
- ``--resume`` reuses the shards when inputs and ingest settings match, and each tile whose result
  was trained with the same settings (scheduler, workers, timeouts, threads, checkpoint interval do
  not count); a changed setting retrains only what it changes.
- ``auto``: the largest of AUTO_SIZES whose densest tile fits memory_budget() / workers, has at most
  AUTO_MAX_HINGES hinges and gives every worker a tile; one extra pass over the log.
"""

from __future__ import annotations

import hashlib
import json
import queue
import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli import __version__
from abhm_cli.atomic import atomic_open, atomic_path
from abhm_cli.config import Settings, dump_yaml, parse_holdout
from abhm_cli.distributed import RUN_INFO, Engine, TileTask, connect, default_workers, engine_of, run_tiles
from abhm_cli.errors import AbhmError, InputError, UsageError
from abhm_cli.formats.csv_points import read_points
from abhm_cli.formats.ros import RosStats
from abhm_cli.formats.tiled_model_npz import TiledModelWriter, entry
from abhm_cli.limits import format_bytes, memory_budget, require_memory
from abhm_cli.model.abhm import POSTERIOR_ARRAYS, gauss_hermite_sigmoid
from abhm_cli.model.priors import derive_priors
from abhm_cli.pipeline import (CONFIG_FILE, MODEL_FILE, STATE_FILE, InputFile, describe_inputs, iter_scans)
from abhm_cli.progress import CountProgress
from abhm_cli.samples import SampleStats, build_samples, count_free, holdout_blocks
from abhm_cli.scan import Scan
from abhm_cli.shards import ShardWriter, TileCounts
from abhm_cli.tiles import (AUTO_SIZES, Bounds, DensityHistogram, TileGrid, TileIndex, auto_tile_size,
                            default_margin, parse_tile_key, tile_key, tile_memory, tile_seed, hinges_in)

TILES_DIR = "tiles"
MANIFEST = "manifest.json"
INGEST_BATCH = 2048
MANIFEST_VERSION = 1
# Settings that change how a build runs, not what it computes: left out of the fingerprints.
EXECUTION_KEYS = {("tiles", "scheduler"), ("tiles", "workers"), ("tiles", "connect_timeout"), ("train", "threads"),
                  ("train", "checkpoint_every")}


class TilesInterrupted(AbhmError):
    """Ctrl-C during the tiles: finished tiles are kept for ``--resume`` (exit code 130)."""

    exit_code = 130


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
    sample_stats: SampleStats
    workers: int
    address: str
    auto: str = ""
    tile_seconds: list[float] = field(default_factory=list)
    peak_rss: list[int] = field(default_factory=list)


# -- settings -------------------------------------------------------------------------------------
def kernel_radius(settings: Settings) -> float:
    priors = derive_priors(settings.model.priors, settings.model.hinge_spacing)
    return settings.model.cutoff * max([priors.lengthscale, *settings.model.aggregation_lengthscales])


def tile_margin(settings: Settings) -> float:
    radius = kernel_radius(settings)
    margin = settings.tiles.margin if settings.tiles.margin is not None else default_margin(radius)
    if margin < radius:
        raise UsageError("tiles.margin", f"{margin:g} m is less than the kernel radius {radius:.3g} m")
    return margin


def _fingerprint(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def _model_settings(settings: Settings) -> dict[str, Any]:
    out = settings.to_dict()
    for section, key in EXECUTION_KEYS:
        out[section].pop(key, None)
    return out


def _ingest_settings(settings: Settings) -> dict[str, Any]:
    return {k: settings.to_dict()[k] for k in ("input", "ros", "samples", "keyframes")}


# -- ingest ---------------------------------------------------------------------------------------
def _batches(scans: Iterator[Scan], size: int) -> Iterator[list[Scan]]:
    batch: list[Scan] = []
    for scan in scans:
        batch.append(scan)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


_END = object()


def _prefetched(batches: Iterator[list[Scan]], depth: int = 2) -> Iterator[list[Scan]]:
    """``batches`` read in a background thread: decoding (mostly Python) overlaps the sampler and
    the routing (large numpy calls that release the GIL). Order kept; a reader's error re-raised."""
    out: queue.Queue[object] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for batch in batches:
                if not put(batch):
                    return
            put(_END)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            put(exc)

    reader = threading.Thread(target=produce, name="abhm-tile-reader", daemon=True)
    reader.start()
    try:
        while (item := out.get()) is not _END:
            if isinstance(item, BaseException):
                raise item
            yield item  # type: ignore[misc]
    finally:
        stop.set()
        reader.join(timeout=5)


@dataclass
class Ingest:
    counts: dict[TileIndex, TileCounts]
    scans_with_beams: np.ndarray
    data_bounds: Bounds | None
    stats: SampleStats
    seconds: float


def _stream(inputs: list[InputFile], settings: Settings, stats: SampleStats, sink: Any) -> np.ndarray:
    """Every sample of the inputs into ``sink`` (a ShardWriter or a DensityHistogram), batch by
    batch; returns the indices of the scans with valid beams."""
    used: list[np.ndarray] = []
    scan_inputs = [i for i in inputs if i.format != "csv-points"]
    if scan_inputs:
        ros_stats, dropped = RosStats(), {}
        for batch in _prefetched(_batches(iter_scans(scan_inputs, settings, ros_stats, dropped), INGEST_BATCH)):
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
            used.append(np.unique(beams.scan).astype(np.int64) + offset)
        if ros_stats.scan_topic:
            stats.reader = ros_stats.summary()
            stats.scans_skipped = dict(ros_stats.skipped)
            stats.warnings = list(ros_stats.warnings)
        stats.scans_skipped.update(dropped)
    offset = stats.scans_read
    for item in inputs:
        if item.format == "csv-points":
            points = read_points(item.path)
            points.scan = points.scan + offset
            offset = int(points.scan.max()) + 1 if len(points) else offset
            stats.occupied_points += int(points.occupied.sum())
            stats.free_points += int(len(points) - points.occupied.sum())
            stats.sources[item.path.name] = len(points)
            if isinstance(sink, ShardWriter):
                sink.add_labelled(points)
            else:
                sink.add(points.xy, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
            used.append(np.unique(points.scan))
    return np.unique(np.concatenate(used)) if used else np.zeros(0, np.int64)


def _histogram_beams(histogram: DensityHistogram, beams: Any) -> None:
    scan = beams.scan.astype(np.int64)
    origin = np.stack([beams.scan_x[scan], beams.scan_y[scan]], axis=1)
    direction = np.stack([beams.dx, beams.dy], axis=1).astype(np.float64)
    hit = beams.hit
    histogram.add(origin[hit] + beams.r[hit, None].astype(np.float64) * direction[hit], np.zeros((0, 2)),
                  np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    length, count = beams.free_lengths()
    keep = count > 0
    histogram.add(np.zeros((0, 2)), origin[keep], direction[keep], length[keep].astype(np.float64), count[keep])


def choose_size(inputs: list[InputFile], settings: Settings, margin: float, workers: int) -> tuple[float, str]:
    """``--tile-size auto``: count samples per cell in one streaming pass, then ``auto_tile_size``."""
    histogram = DensityHistogram()
    _stream(inputs, settings, SampleStats(), histogram)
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


def ingest(inputs: list[InputFile], settings: Settings, grid: TileGrid, shard_dir: Path) -> Ingest:
    started = time.monotonic()
    if shard_dir.exists():
        shutil.rmtree(shard_dir)
    writer = ShardWriter(shard_dir, grid)
    stats = SampleStats()
    scans = _stream(inputs, settings, stats, writer)
    return Ingest(writer.counts, scans, None if writer.extent.empty else writer.extent.bounds(), stats,
                  time.monotonic() - started)


# -- the build ------------------------------------------------------------------------------------
class Manifest:
    """``DIR/tiles/manifest.json``: the grid, the shards' counts and the finished tiles."""

    def __init__(self, path: Path, data: dict[str, Any]) -> None:
        self.path = path
        self.data = data

    @classmethod
    def load(cls, path: Path) -> "Manifest":
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(path, f"unreadable tile manifest: {exc}") from None
        if data.get("version") != MANIFEST_VERSION:
            raise InputError(path, "tile manifest of another abhm version; build again with --force")
        return cls(path, data)

    def save(self) -> None:
        with atomic_open(self.path) as handle:
            json.dump(self.data, handle, indent=1, sort_keys=True)


def build_tiled(paths: list[Path], out_dir: Path, settings: Settings, *, force: bool = False, resume: bool = False,
                progress: bool | None = None, client: Any = None) -> TiledBuildResult:
    """The tiled build; ``client``: a ``distributed.Client`` to use instead of ``settings.tiles``'s."""
    started = time.monotonic()
    tiles_dir = out_dir / TILES_DIR
    manifest_path = tiles_dir / MANIFEST
    if resume and not manifest_path.exists():
        raise UsageError(manifest_path, "no tiled build to resume")
    if not resume and not force and out_dir.exists() and any(out_dir.iterdir()):
        raise UsageError(out_dir, "output directory is not empty (use --force to overwrite, --resume to continue)")
    for path in paths:
        if not path.exists():
            raise InputError(path, "no such file")
    margin = tile_margin(settings)
    manifest = Manifest.load(manifest_path) if resume else None
    # The cluster first: an unreachable scheduler fails before the logs are hashed and read, not after.
    with (nullcontext(engine_of(client)) if client is not None else connect(settings.tiles)) as engine:
        inputs = describe_inputs(paths)
        if manifest is not None and manifest.data["inputs"] != [i.sha256 for i in inputs]:
            raise UsageError(out_dir, "--resume with different input files than the interrupted build")
        if force and not resume and out_dir.exists():
            shutil.rmtree(tiles_dir, ignore_errors=True)
            for name in (MODEL_FILE, CONFIG_FILE, STATE_FILE):
                (out_dir / name).unlink(missing_ok=True)
        created = not out_dir.exists()
        out_dir.mkdir(parents=True, exist_ok=True)
        try:
            manifest = _ingest_phase(inputs, settings, margin, engine.workers, tiles_dir, manifest)
        except BaseException:
            if not resume:                     # nothing half-written: bad input leaves no shards behind
                shutil.rmtree(tiles_dir, ignore_errors=True)
                if created and not any(out_dir.iterdir()):
                    out_dir.rmdir()
            raise
        with atomic_open(out_dir / CONFIG_FILE) as handle:
            handle.write(dump_yaml(settings))
        with atomic_open(out_dir / STATE_FILE) as handle:
            json.dump({"inputs": [i.to_dict() for i in inputs], "tiled": True}, handle, indent=2)
        data = manifest.data
        grid = TileGrid(float(data["grid"]["size"]), float(data["grid"]["margin"]), tuple(data["grid"]["origin"]))  # type: ignore[arg-type]
        held = np.load(tiles_dir / "held_out_scans.npy", allow_pickle=False)
        model_print = _fingerprint({"ingest": data["ingest"], "model": _model_settings(settings), "held": held.tolist()})
        keys = sorted(data["tiles"], key=lambda k: parse_tile_key(k)[::-1])
        results_dir = tiles_dir / "results"
        results_dir.mkdir(parents=True, exist_ok=True)
        todo = [k for k in keys if data["done"].get(k, {}).get("fingerprint") != model_print
                or not (results_dir / f"{k}.npz").exists()]
        train_started = time.monotonic()
        bar = CountProgress(len(keys), enabled=progress)
        finished = [len(keys) - len(todo)]
        bar.update(finished[0])

        def done(task: TileTask, arrays: dict[str, np.ndarray]) -> None:
            key = tile_key(task.index)
            with atomic_path(results_dir / f"{key}.npz") as tmp:
                with open(tmp, "wb") as handle:
                    np.savez(handle, **arrays)
            info = {k: float(arrays[k]) for k in RUN_INFO if k in arrays}
            data["done"][key] = {"fingerprint": model_print, **info,
                                 "samples": int(arrays["counts"][0]), "occupied": int(arrays["counts"][1])}
            manifest.save()
            finished[0] += 1
            bar.update(finished[0])

        try:
            run_tiles(engine, [_task(engine, tiles_dir, k, grid, settings, held, model_print) for k in todo], done)
        except KeyboardInterrupt:
            bar.close()
            raise TilesInterrupted(manifest_path, f"interrupted with {finished[0]} of {len(keys)} tiles done; "
                                                  "continue with --resume") from None
        bar.close()
        train_seconds = time.monotonic() - train_started
        workers, address = engine.workers, engine.address

    stats = SampleStats(**data["sample_stats"])
    model_path = out_dir / MODEL_FILE
    summary = _assemble(model_path, results_dir, keys, data, grid, settings, inputs, held, stats, train_seconds)
    return TiledBuildResult(out_dir, model_path, grid, len(keys), len(todo), len(keys) - len(todo),
                            stats.occupied_points + stats.free_points, summary["train_samples"], int(held.shape[0]),
                            summary["hinges"], time.monotonic() - started, train_seconds, stats, workers, address,
                            data.get("auto", ""), [float(data["done"][k].get("train_seconds", 0.0)) for k in keys],
                            [int(data["done"][k].get("peak_rss", 0)) for k in keys])


def _ingest_phase(inputs: list[InputFile], settings: Settings, margin: float, workers: int, tiles_dir: Path,
                  manifest: Manifest | None) -> Manifest:
    """Shards and hold-out of the inputs: those of ``manifest`` when its ingest matches, else anew."""
    ingest_print = _fingerprint({"inputs": [i.sha256 for i in inputs], "settings": _ingest_settings(settings),
                                 "size": settings.tiles.size, "margin": margin, "holdout": settings.holdout.spec,
                                 "seed": settings.train.seed})
    if manifest is not None and manifest.data.get("ingest") == ingest_print and manifest.data.get("ingested"):
        return manifest
    auto = ""
    size = settings.tiles.size_metres()
    if size is None:
        size, auto = choose_size(inputs, settings, margin, workers)
    grid = TileGrid(size, margin)
    manifest = Manifest(tiles_dir / MANIFEST, {"version": MANIFEST_VERSION, "inputs": [i.sha256 for i in inputs],
                                               "ingest": ingest_print, "ingested": False, "grid": grid.to_dict(),
                                               "done": {}})
    tiles_dir.mkdir(parents=True, exist_ok=True)
    result = ingest(inputs, settings, grid, tiles_dir / "shards")
    if not result.counts:
        names = ", ".join(i.path.name for i in inputs)
        raise InputError(inputs[0].path if len(inputs) == 1 else names, f"no usable scans ({result.stats.summary()})")
    holdout = parse_holdout(settings.holdout.spec)
    held = np.zeros(0, dtype=np.int64)
    if holdout is not None:
        held = holdout_blocks(result.scans_with_beams, holdout[0], holdout[1], settings.train.seed)
    with atomic_path(tiles_dir / "held_out_scans.npy") as tmp:
        with open(tmp, "wb") as handle:
            np.save(handle, held)
    manifest.data.update({
        "ingested": True, "auto": auto, "data_bounds": list(result.data_bounds or (0, 0, 0, 0)),
        "ingest_seconds": result.seconds, "sample_stats": result.stats.to_dict(),
        "tiles": {tile_key(k): c.to_dict() for k, c in sorted(result.counts.items())},
    })
    manifest.save()
    return manifest


def _task(engine: Engine, tiles_dir: Path, key: str, grid: TileGrid, settings: Settings, held: np.ndarray,
          model_print: str) -> TileTask:
    index = parse_tile_key(key)
    shard_path = tiles_dir / "shards" / f"{key}.shard"
    # An embedded cluster shares this disk; a remote one gets the shard's bytes.
    shard: str | bytes = str(shard_path.resolve()) if engine.local else shard_path.read_bytes()
    return TileTask(index, shard, settings.to_dict(), tile_seed(settings.train.seed, index), grid.region(index), held,
                    _fingerprint({"model": model_print, "tile": key}))


def _assemble(model_path: Path, results_dir: Path, keys: list[str], data: dict[str, Any], grid: TileGrid,
              settings: Settings, inputs: list[InputFile], held: np.ndarray, stats: SampleStats,
              train_seconds: float) -> dict[str, Any]:
    """Write ``model.npz`` from the tiles' results, one tile in memory at a time."""
    priors = derive_priors(settings.model.priors, settings.model.hinge_spacing)
    empty_p, empty_v = (float(v[0]) for v in gauss_hermite_sigmoid(torch.tensor([float(priors.weight_mean)], dtype=torch.float64),
                                                                     torch.tensor([float(priors.weight_var)], dtype=torch.float64)))
    tiles_meta: list[dict[str, Any]] = []
    hinges = train_samples = occupied = 0
    bounds: list[Bounds] = []
    kernels = 1
    with TiledModelWriter(model_path) as writer:
        for key in keys:
            done = data["done"][key]
            if done["samples"] == 0:
                continue                            # every sample of the tile was held out
            with np.load(results_dir / f"{key}.npz", allow_pickle=False) as arrays:
                for name in (*POSTERIOR_ARRAYS, "elbo", "hinge_bounds"):
                    writer.add(entry(key, name), arrays[name])
                m = int(arrays["position_mean"].shape[0])
                kernels = int(arrays["weight_mean"].shape[1])
                hb = tuple(float(v) for v in arrays["hinge_bounds"])
                elbo = arrays["elbo"]
            index = parse_tile_key(key)
            bounds.append(hb)  # type: ignore[arg-type]
            hinges += m
            train_samples += done["samples"]
            occupied += done["occupied"]
            tiles_meta.append({"key": key, "index": list(index), "core": list(grid.core(index)),
                               "region": list(grid.region(index)), "hinge_bounds": list(hb), "hinges": m,
                               "samples": done["samples"], "occupied": done["occupied"],
                               "shard": data["tiles"][key], "seed": tile_seed(settings.train.seed, index),
                               "seconds": done.get("train_seconds"),
                               "final_elbo_per_point": float(elbo[-1, 1]) if len(elbo) else None})
        writer.add("held_out_scans", held)
        model_settings = settings.to_dict()
        all_bounds = (min(b[0] for b in bounds), min(b[1] for b in bounds), max(b[2] for b in bounds),
                      max(b[3] for b in bounds)) if bounds else (0.0, 0.0, 0.0, 0.0)
        meta = {
            "abhm_version": __version__,
            "settings": model_settings,
            "priors": priors.to_dict(),
            "radius": kernel_radius(settings),
            "bounds": list(all_bounds),
            "data_bounds": data["data_bounds"],
            "inputs": [i.to_dict() for i in inputs],
            "seed": settings.train.seed,
            "holdout": {"spec": settings.holdout.spec, "scans": int(held.shape[0])},
            "model": {"hinges": hinges, "kernels_per_hinge": kernels,
                      "aggregated": bool(settings.model.aggregation_lengthscales),
                      "learn_positions": settings.model.learn_positions,
                      "learn_lengthscales": settings.model.learn_lengthscales and not settings.model.aggregation_lengthscales},
            "training": {"steps": settings.train.iterations, "seconds": round(train_seconds, 3),
                         "tile_seconds_total": round(sum(float(t["seconds"] or 0) for t in tiles_meta), 3),
                         "resumed_from": None, "samples": stats.occupied_points + stats.free_points,
                         "train_samples": train_samples, "occupied": occupied, "free": train_samples - occupied,
                         "final_elbo_per_point": None, "sample_stats": stats.to_dict()},
            "tiles": {**grid.to_dict(), "tiles": tiles_meta, "auto": data.get("auto", ""),
                      "empty": {"occupancy": empty_p, "variance": empty_v,
                                "rule": "E and Var of sigmoid(f), f ~ N(weight_mean, weight_var)"},
                      "blend": grid.blend, "weights": "products of per-axis quintic smootherstep ramps over "
                                                      "[edge - blend, edge + blend]; mixture of tiles"},
        }
        writer.finish(meta)
    return {"hinges": hinges, "train_samples": train_samples}


# -- inspect ------------------------------------------------------------------------------------------
def plan(paths: list[Path], settings: Settings) -> dict[str, Any]:
    """The tiles a build would make and the samples in each (nothing written)."""
    inputs = describe_inputs(paths)
    margin = tile_margin(settings)
    workers = settings.tiles.workers or default_workers()
    auto = ""
    size = settings.tiles.size_metres()
    if size is None:
        size, auto = choose_size(inputs, settings, margin, workers)
    grid = TileGrid(size, margin)
    writer = ShardWriter(None, grid)
    stats = SampleStats()
    _stream(inputs, settings, stats, writer)
    tiles = []
    for index, counts in sorted(writer.counts.items(), key=lambda kv: kv[0][::-1]):
        hinges = hinges_in(size + 2 * margin, settings.model.hinge_spacing)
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

