"""Ground-truth occupancy rasters (``.npz``): the static world of a simulation, for evaluation.

Layout, axes and units are specified in ``formats/ground-truth.md``. Row 0 of every array is the
LOWEST y; column 0 the lowest x; cell (r, c) covers
``[ox + c*res, ox + (c+1)*res) x [oy + r*res, oy + (r+1)*res)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.atomic import atomic_path
from abhm_cli.errors import InputError
from abhm_cli.formats.detect import require_file
from abhm_cli.formats.npz_reader import NpzError, NpzReader, PickledArrayError, json_depth
from abhm_cli.limits import require_memory

SCHEMA = 2
READABLE_SCHEMAS = (1, 2)   # schema 1 has no doors
ARRAYS = ("occupied", "observed", "meta")
# Jitter stays this far (as a fraction of a cell) from cell edges so that floating-point rounding
# can never move a sampled point into the neighbouring cell.
_EDGE = 1e-6


@dataclass(frozen=True)
class Door:
    """A doorway through a straight wall: the centre of its opening, the unit direction across the
    wall, the opening's width along the wall and the wall's thickness (metres, world frame)."""

    centre: tuple[float, float]
    across: tuple[float, float]
    width: float
    depth: float

    def to_dict(self) -> dict[str, Any]:
        return {"centre": list(self.centre), "across": list(self.across), "width": self.width, "depth": self.depth}


@dataclass
class GroundTruth:
    """A boolean occupancy raster plus the cells the sensor observed."""

    occupied: np.ndarray             # (H, W) bool; row 0 is the lowest y, x grows with column
    observed: np.ndarray             # (H, W) bool: cells some beam traversed or hit
    resolution: float                # metres per cell
    origin: tuple[float, float]      # world (x, y) of the lower-left corner of cell (0, 0)
    world: str = ""                  # provenance, stored in meta: the simulated world type
    seed: int | None = None          # provenance: the simulation seed
    doors: list[Door] | None = None  # every doorway of the world; None: not recorded (schema 1 files)

    def __post_init__(self) -> None:
        self.occupied = np.asarray(self.occupied, dtype=bool)
        self.observed = np.asarray(self.observed, dtype=bool)
        self.resolution = float(self.resolution)
        self.origin = (float(self.origin[0]), float(self.origin[1]))
        if self.occupied.ndim != 2 or self.occupied.shape != self.observed.shape:
            raise ValueError(f"occupied {self.occupied.shape} and observed {self.observed.shape} must be equal "
                             f"2-D shapes")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be positive, not {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the raster in world coordinates."""
        h, w = self.shape
        ox, oy = self.origin
        return ox, oy, ox + w * self.resolution, oy + h * self.resolution

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, inside) of the cells containing each point; rows/cols are 0 where outside."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        h, w = self.shape
        fc = np.floor((pts[:, 0] - self.origin[0]) / self.resolution)
        fr = np.floor((pts[:, 1] - self.origin[1]) / self.resolution)
        with np.errstate(invalid="ignore"):
            inside = (fc >= 0) & (fc < w) & (fr >= 0) & (fr < h)  # NaN compares False: outside
        rows = np.where(inside, fr, 0).astype(np.int64)
        cols = np.where(inside, fc, 0).astype(np.int64)
        return rows, cols, inside

    def occupancy_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) uint8: 1 where the point's cell is occupied; points outside the raster give 0."""
        rows, cols, inside = self.cell_index(xy)
        return (self.occupied[rows, cols] & inside).astype(np.uint8)

    def observed_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: whether the point's cell was observed; points outside give False."""
        rows, cols, inside = self.cell_index(xy)
        return self.observed[rows, cols] & inside

    def sample_points(
        self,
        n: int,
        seed: int,
        *,
        observed_only: bool = True,
        occupied_fraction: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draw ``n`` labelled points: cells uniformly at random (with replacement), jittered inside.

        ``occupied_fraction`` None keeps the natural proportion of the candidate cells; a number
        stratifies: ``round(n * fraction)`` points from occupied cells, the rest from free ones.
        Returns ``(xy (n, 2) float64, labels (n,) uint8)``.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, not {n}")
        rng = np.random.default_rng(seed)
        candidates = self.observed if observed_only else np.ones(self.shape, dtype=bool)
        if occupied_fraction is None:
            cells = _draw(np.flatnonzero(candidates), n, rng, "candidate")
        else:
            if not 0.0 <= occupied_fraction <= 1.0:
                raise ValueError(f"occupied_fraction must be in [0, 1], not {occupied_fraction}")
            n_occ = int(round(n * occupied_fraction))
            occ = _draw(np.flatnonzero(candidates & self.occupied), n_occ, rng, "occupied")
            free = _draw(np.flatnonzero(candidates & ~self.occupied), n - n_occ, rng, "free")
            cells = rng.permutation(np.concatenate([occ, free]))
        rows, cols = np.divmod(cells, self.shape[1])
        jitter = _EDGE + (1.0 - 2.0 * _EDGE) * rng.random((cells.size, 2))
        xy = np.empty((cells.size, 2))
        xy[:, 0] = self.origin[0] + (cols + jitter[:, 0]) * self.resolution
        xy[:, 1] = self.origin[1] + (rows + jitter[:, 1]) * self.resolution
        return xy, self.occupied[rows, cols].astype(np.uint8)


def _draw(cells: np.ndarray, n: int, rng: np.random.Generator, what: str) -> np.ndarray:
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if cells.size == 0:
        raise ValueError(f"no {what} cells to sample from")
    return cells[rng.integers(0, cells.size, size=n)]


def save_ground_truth(path: Path, truth: GroundTruth) -> None:
    """Write ``truth`` as a compressed ``.npz`` (atomically; the name is used as given)."""
    meta = {
        "schema": SCHEMA,
        "resolution": truth.resolution,
        "origin": [truth.origin[0], truth.origin[1]],
        "world": truth.world,
        "seed": truth.seed,
        "doors": [d.to_dict() for d in truth.doors or []],
    }
    with atomic_path(path) as tmp:
        # A file handle, not a name: np.savez would append ".npz" to a name lacking it.
        with open(tmp, "wb") as handle:
            np.savez_compressed(
                handle,
                occupied=truth.occupied.astype(np.uint8),
                observed=truth.observed.astype(np.uint8),
                meta=np.array(json.dumps(meta)),
            )


def load_ground_truth(path: Path) -> GroundTruth:
    """Read a ground-truth ``.npz``; anything missing or malformed raises ``InputError(path, ...)``."""
    path = require_file(path, "is a directory, not a ground-truth .npz file")
    arrays = _read_arrays(path)
    meta = _parse_meta(path, arrays["meta"])
    occupied = _binary_raster(path, arrays["occupied"], "occupied")
    observed = _binary_raster(path, arrays["observed"], "observed")
    if occupied.shape != observed.shape:
        raise InputError(path, f"occupied {occupied.shape} and observed {observed.shape} differ in shape")
    return GroundTruth(occupied, observed, meta["resolution"], meta["origin"], meta["world"], meta["seed"],
                       meta["doors"])


MAX_META_CHARS = 1 << 16
BYTES_PER_CELL = 8  # both rasters as stored, and as booleans, while they are checked


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The three arrays, read boundedly (formats.npz_reader): headers and sizes first, nothing
    decompressed that the file does not name, nothing allocated beyond the memory budget."""
    try:
        with open(path, "rb") as handle:
            magic = handle.read(6)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    if magic.startswith(b"\x93NUMPY"):
        raise InputError(path, "not an .npz archive: a bare .npy array")
    if not magic.startswith(b"PK"):
        raise InputError(path, "not an .npz archive (not a zip file)")
    try:
        with NpzReader(path) as npz:
            missing = [name for name in ARRAYS if not npz.has(name)]
            if missing:
                raise InputError(path, f"not a ground-truth file: missing array(s) {', '.join(missing)}")
            headers = {name: npz.header(name) for name in ARRAYS}
            meta = headers["meta"]
            if meta.shape != () or meta.dtype.kind != "U" or meta.dtype.itemsize // 4 > MAX_META_CHARS:
                raise InputError(path, "meta must be a 0-d unicode array holding a JSON object (at most "
                                       f"{MAX_META_CHARS} characters)")
            cells = sum(math.prod(headers[n].shape) for n in ("occupied", "observed"))
            require_memory(cells * BYTES_PER_CELL, f"loading this ground truth ({cells} cells)",
                           "use a machine with more memory", path=path, error=InputError)
            return {name: npz.read(name) for name in ARRAYS}
    except PickledArrayError:
        raise InputError(path, "holds pickled (object) arrays, which are never loaded") from None
    except NpzError as exc:
        raise InputError(path, f"corrupt .npz archive ({exc})") from None
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None


def _parse_meta(path: Path, raw: np.ndarray) -> dict[str, Any]:
    if raw.ndim != 0 or raw.dtype.kind != "U":
        raise InputError(path, "meta must be a 0-d unicode array holding a JSON object")
    text = str(raw[()])
    if json_depth(text) > 8:
        raise InputError(path, "meta is nested too deeply for a ground-truth file")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"meta is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise InputError(path, "meta must be a JSON object")
    schema = meta.get("schema")
    if isinstance(schema, bool) or schema not in READABLE_SCHEMAS:
        readable = " and ".join(str(v) for v in READABLE_SCHEMAS)
        raise InputError(path, f"unsupported ground-truth schema {schema!r} (this abhm reads {readable})")
    res = meta.get("resolution")
    if isinstance(res, bool) or not isinstance(res, (int, float)) or not (math.isfinite(res) and res > 0):
        raise InputError(path, f"meta resolution must be a positive number, not {res!r}")
    origin = meta.get("origin")
    if (
        not isinstance(origin, list)
        or len(origin) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
    ):
        raise InputError(path, f"meta origin must be [x, y] finite numbers, not {origin!r}")
    world = meta.get("world", "")
    seed = meta.get("seed")
    if not isinstance(world, str) or not (seed is None or (isinstance(seed, int) and not isinstance(seed, bool))):
        raise InputError(path, "meta world must be a string and seed an integer or null")
    doors = _parse_doors(path, meta.get("doors")) if schema >= 2 else None
    return {"resolution": float(res), "origin": (float(origin[0]), float(origin[1])), "world": world, "seed": seed,
            "doors": doors}


def _numbers(value: Any, count: int) -> bool:
    return (isinstance(value, list) and len(value) == count
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))


def _parse_doors(path: Path, raw: Any) -> list[Door]:
    if not isinstance(raw, list):
        raise InputError(path, f"meta doors must be a list (schema 2), not {raw!r}")
    doors = []
    for k, item in enumerate(raw):
        ok = (isinstance(item, dict) and _numbers(item.get("centre"), 2) and _numbers(item.get("across"), 2)
              and _numbers([item.get("width"), item.get("depth")], 2))
        norm = math.hypot(*item["across"]) if ok else 0.0
        if not ok or norm < 1e-9 or item["width"] <= 0 or item["depth"] < 0:
            raise InputError(path, f"meta doors[{k}] must have centre [x, y], a non-zero across [ux, uy], width > 0 "
                                   f"and depth >= 0, not {item!r}")
        doors.append(Door((float(item["centre"][0]), float(item["centre"][1])),
                          (item["across"][0] / norm, item["across"][1] / norm),
                          float(item["width"]), float(item["depth"])))
    return doors


def _binary_raster(path: Path, raw: np.ndarray, name: str) -> np.ndarray:
    if raw.ndim != 2 or raw.size == 0:
        raise InputError(path, f"{name} must be a non-empty 2-D array, not shape {raw.shape}")
    if raw.dtype != np.uint8 and raw.dtype != np.bool_:
        raise InputError(path, f"{name} must be uint8, not {raw.dtype}")
    if raw.dtype == np.uint8 and raw.max() > 1:
        raise InputError(path, f"{name} holds values other than 0 and 1 (max {int(raw.max())})")
    return raw.astype(bool)
