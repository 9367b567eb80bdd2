"""The model file: ``model.npz`` with posterior arrays and a JSON metadata entry (spec: formats/model-npz.md).

Written with ``numpy.savez_compressed``: every entry is a plain numeric array, and the metadata is a
0-d unicode array holding JSON, so it loads with ``numpy.load(path, allow_pickle=False)``.

Reading is bounded (``formats.npz_reader``): only the entries the spec names are read, the metadata
first (at most ``MAX_META_CHARS`` characters, ``MAX_META_DEPTH`` levels) and validated strictly;
its hinge and kernel counts then fix every array's dtype and shape, which are checked against the
zip and ``.npy`` headers before anything is decompressed. ``check_model`` is the one validation,
run by the writer too, so abhm never writes a model it would refuse to read.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from abhm_cli.atomic import atomic_path
from abhm_cli.errors import InputError
from abhm_cli.formats.detect import require_file
from abhm_cli.formats.model_meta import SCHEMA_VERSION, ModelMeta, check_meta
from abhm_cli.formats.npz_reader import NpzError, NpzReader
from abhm_cli.limits import require_memory
from abhm_cli.model.abhm import POSTERIOR_ARRAYS
from abhm_cli.observation import ObservationRecord

MAX_META_CHARS = 1 << 20
MAX_META_DEPTH = 32
MAX_ELBO_ROWS = 10_000_000
# Means and standard deviations beyond these overflow float32 arithmetic in predict (std^2, exp).
MAX_MAGNITUDE = 1e15
MAX_LOG_GAMMA = 80.0
# Hinges further than this many (prior position std + radius) from where they started flew apart.
MAX_DRIFT = 20.0
# Bytes held per stored byte while a model is loaded and rebuilt (arrays, parameters, tables).
LOAD_FACTOR = 4


def save_model(path: Path, arrays: dict[str, np.ndarray], meta: ModelMeta) -> None:
    entries = {name: np.asarray(value) for name, value in arrays.items()}
    check_model(entries, meta)
    entries["meta"] = np.array(json.dumps(meta.to_dict(), sort_keys=True))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **entries)  # type: ignore[arg-type]  # numpy types **kwds as allow_pickle


def load_model(path: Path) -> tuple[dict[str, np.ndarray], ModelMeta]:
    path = require_file(path, "is a directory, expected a model.npz file")
    try:
        with NpzReader(path) as npz:
            return _read(npz, path)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    except NpzError as exc:
        raise InputError(path, f"corrupt model: {exc}") from None
    except ValueError as exc:
        raise InputError(path, f"corrupt model: {exc}") from None


def _read(npz: NpzReader, path: Path) -> tuple[dict[str, np.ndarray], ModelMeta]:
    if not npz.has("meta"):
        raise InputError(path, "not an abhm model: no 'meta' entry")
    raw = npz.read_json("meta", max_chars=MAX_META_CHARS, max_depth=MAX_META_DEPTH)
    if isinstance(raw, dict) and raw.get("layout") == "tiled":  # hook: tiles (issue 11)
        raise InputError(path, "is a tiled model (formats/model-npz.md, Tiled models): open it with "
                               "pipeline.open_model")
    check_meta(raw)
    if raw["schema_version"] > SCHEMA_VERSION:
        raise InputError(path, f"model schema {raw['schema_version']} is newer than this abhm reads ({SCHEMA_VERSION})")
    meta = ModelMeta.from_dict(raw)
    arrays = read_arrays(npz, meta, path)
    check_extent(arrays, meta)
    return arrays, meta


def read_arrays(npz: NpzReader, meta: ModelMeta, path: Path, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays ``expected_arrays(meta)`` names (entry ``prefix + name``), each header checked
    against the spec before any data is decompressed, the total against the memory budget, then the
    values (``check_arrays``). A tiled model reads each tile so, under its prefix."""
    expected = expected_arrays(meta)
    missing = [name for name in expected if not npz.has(prefix + name) and name not in OPTIONAL_ARRAYS]
    if missing:
        raise ValueError(f"missing arrays {', '.join(prefix + m for m in missing)}")
    present = [name for name in expected if npz.has(prefix + name)]
    headers = {name: npz.header(prefix + name) for name in present}
    for name in present:  # shapes and dtypes first, before any data is decompressed
        dtype, shape = expected[name]
        header = headers[name]
        if header.dtype != np.dtype(dtype):
            raise ValueError(f"array {prefix + name!r} is {header.dtype}, the spec says {np.dtype(dtype)}")
        if len(shape) != len(header.shape) or any(e is not None and e != s for e, s in zip(shape, header.shape)):
            raise ValueError(f"array {prefix + name!r} has shape {header.shape}, but the model has "
                             f"{meta.model.hinges} hinges x {meta.model.kernels_per_hinge} kernels "
                             f"(expected {_shape_text(shape)})")
    if "elbo" in headers and headers["elbo"].shape[0] > _max_elbo_rows(meta):
        raise ValueError(f"array {prefix + 'elbo'!r} has {headers['elbo'].shape[0]} rows for "
                         f"{meta.training.steps} steps")
    total = sum(h.nbytes for h in headers.values())
    require_memory(total * LOAD_FACTOR, f"loading this model ({meta.model.hinges} hinges)",
                   "use a machine with more memory", path=path, error=InputError)
    arrays = {name: npz.read(prefix + name) for name in present}
    arrays.setdefault("held_out_scans", np.zeros(0, dtype=np.int64))
    arrays.setdefault("elbo", np.zeros((0, 4), dtype=np.float64))
    check_arrays(arrays, meta)
    return arrays


OPTIONAL_ARRAYS = ("held_out_scans", "elbo")  # observed_runs is required where meta has observation


def _largest_position_std(arrays: dict[str, np.ndarray], meta: ModelMeta) -> float:
    """The largest prior position std of any hinge: the priors scale with each hinge's spacing."""
    std = math.sqrt(meta.priors.position_var)
    if "hinge_spacing" in arrays and arrays["hinge_spacing"].size:
        std *= float(arrays["hinge_spacing"].max()) / meta.spacing_of_priors
    return std


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _max_elbo_rows(meta: ModelMeta) -> int:
    steps = meta.training.steps
    return steps + 1 if steps is not None else MAX_ELBO_ROWS


def expected_arrays(meta: ModelMeta) -> dict[str, tuple[str, tuple[int | None, ...]]]:
    """dtype and shape of every array the spec names, from the model's own dimensions."""
    m, r = meta.model.hinges, meta.model.kernels_per_hinge
    out: dict[str, tuple[str, tuple[int | None, ...]]] = {
        "position_mean": ("float32", (m, 2)),
        "position_std": ("float32", (m, 2)),
        "prior_positions": ("float32", (m, 2)),
        "log_gamma_mean": ("float32", (m, r, 2)),
        "log_gamma_std": ("float32", (m, r, 2)),
        "weight_mean": ("float32", (m, r)),
        "weight_std": ("float32", (m, r)),
        "bias": ("float32", (2,)),
        "held_out_scans": ("int64", (meta.holdout.scans,) if meta.holdout is not None else (None,)),
        "elbo": ("float64", (None, 4)),
    }
    if meta.schema_version >= 2:
        out["hinge_radius"] = ("float32", (m,))
        out["hinge_spacing"] = ("float32", (m,))
    if meta.observation is not None:
        out["observed_runs"] = ("int32", (meta.observation.runs, 3))
    assert set(POSTERIOR_ARRAYS) <= set(out)
    return out


def check_model(arrays: dict[str, np.ndarray], meta: ModelMeta) -> None:
    """Raise ValueError naming what makes ``arrays`` + ``meta`` a model abhm must not use."""
    check_meta(meta.to_dict())
    check_arrays(arrays, meta)
    check_extent(arrays, meta)


def check_extent(arrays: dict[str, np.ndarray], meta: ModelMeta) -> None:
    """The training data's extent (what ``predict`` rasters by default) lies where the hinges are:
    every sample has a hinge within a spacing (data and grid placements; a random placement within
    MAX_DRIFT spacings), so data bounds far beyond them ask for work the model cannot back. An
    untiled model's check (a tile's hinges cover only its part of the map)."""
    positions = arrays["prior_positions"]
    if meta.data_bounds is None or positions.shape[0] == 0:
        return
    spacing = float(arrays["hinge_spacing"].max()) if "hinge_spacing" in arrays else meta.spacing_of_priors
    pad = MAX_DRIFT * spacing + meta.radius
    low, high = positions.min(axis=0).astype(np.float64) - pad, positions.max(axis=0).astype(np.float64) + pad
    xmin, ymin, xmax, ymax = meta.data_bounds
    if xmin < low[0] or ymin < low[1] or xmax > high[0] or ymax > high[1]:
        raise ValueError(f"data_bounds {list(meta.data_bounds)} reach beyond the hinges ([{low[0]:.6g}, {low[1]:.6g}, "
                         f"{high[0]:.6g}, {high[1]:.6g}] with {pad:.3g} m around them)")


def check_arrays(arrays: dict[str, np.ndarray], meta: ModelMeta) -> None:
    """``check_model`` for metadata already checked (a tiled model checks its meta once, its tiles
    one by one)."""
    for name, (dtype, shape) in expected_arrays(meta).items():
        if name not in arrays:
            if name in OPTIONAL_ARRAYS:
                continue
            raise ValueError(f"missing array {name!r}")
        a = np.asarray(arrays[name])
        if a.dtype != np.dtype(dtype):
            raise ValueError(f"array {name!r} is {a.dtype}, the spec says {np.dtype(dtype)}")
        if len(shape) != a.ndim or any(e is not None and e != s for e, s in zip(shape, a.shape)):
            raise ValueError(f"array {name!r} has shape {a.shape}, expected {_shape_text(shape)}")
    check_posterior(arrays, _largest_position_std(arrays, meta), meta.radius)
    _check_hinges(arrays, meta)
    held = arrays.get("held_out_scans")
    if held is not None and held.size and int(held.min()) < 0:
        raise ValueError("negative held-out scan indices")
    if meta.observation is not None:
        record = ObservationRecord(meta.observation.resolution, np.asarray(arrays["observed_runs"]))
        record.validate()
        if record.cells != meta.observation.cells:
            raise ValueError(f"observed_runs hold {record.cells} cells, the metadata says {meta.observation.cells}")


def _check_hinges(arrays: dict[str, np.ndarray], meta: ModelMeta) -> None:
    """Each hinge's spacing is one the stored settings place hinges at, its radius the one that
    spacing gives (model/build.py), and it starts inside the hinges' bounds: the radius sizes the
    work of every prediction, so it is bounded by the settings, not by the file."""
    model = meta.settings["model"]
    radius = arrays.get("hinge_radius")
    if radius is not None and radius.size and float(radius.max()) > meta.radius * (1 + 1e-6):
        raise ValueError(f"hinge_radius reaches {float(radius.max()):.6g} m, more than the model's radius "
                         f"{meta.radius:.6g} m")
    spacing = arrays.get("hinge_spacing")
    if spacing is not None and radius is not None:
        aggregated = model["aggregation_lengthscales"]
        allowed = {np.float32(model["hinge_spacing"])}
        if model["placement"] == "data" and model["surface_spacing"] > 0 and not aggregated:
            allowed.add(np.float32(model["surface_spacing"]))
        if not np.isin(spacing, np.array(sorted(allowed), dtype=np.float32)).all():
            raise ValueError(f"hinge_spacing holds spacings other than the stored settings' "
                             f"{', '.join(f'{v:g}' for v in sorted(allowed))} m")
        if aggregated:
            expected = np.full(spacing.shape, model["cutoff"] * max(aggregated))
        else:
            expected = model["cutoff"] * meta.priors.lengthscale * spacing.astype(np.float64) / meta.spacing_of_priors
        if not np.allclose(radius, expected, rtol=1e-6, atol=0.0):
            raise ValueError("hinge_radius is not model.cutoff x each hinge's prior lengthscale (the stored settings)")
    box = meta.bounds
    pad = float(spacing.max()) if spacing is not None and spacing.size else meta.spacing_of_priors
    positions = arrays["prior_positions"]
    if positions.size and (float(positions[:, 0].min()) < box[0] - pad or float(positions[:, 1].min()) < box[1] - pad
                           or float(positions[:, 0].max()) > box[2] + pad
                           or float(positions[:, 1].max()) > box[3] + pad):
        raise ValueError(f"prior_positions lie outside the hinges' bounds {list(box)}")


def check_posterior(arrays: dict[str, np.ndarray], position_std: float, radius: float) -> None:
    """ValueError naming what makes these posterior arrays (``POSTERIOR_ARRAYS``, with or without
    the per-hinge ones) unusable: non-finite or runaway values, negative standard deviations,
    collapsed lengthscales, hinges further than MAX_DRIFT x (``position_std`` + ``radius``) from
    where they started. A model file and a checkpoint are checked alike."""
    for name in POSTERIOR_ARRAYS:
        a = arrays[name]
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite values in {name}")
        if float(np.max(np.abs(a), initial=0.0)) > MAX_MAGNITUDE:
            raise ValueError(f"{name} holds values beyond {MAX_MAGNITUDE:g}")
    for name in ("position_std", "log_gamma_std", "weight_std"):
        if np.any(arrays[name] < 0):
            raise ValueError(f"negative standard deviations in {name}")
    for name in ("hinge_radius", "hinge_spacing"):
        if name in arrays and not (np.all(np.isfinite(arrays[name])) and np.all(arrays[name] > 0)
                                   and float(arrays[name].max(initial=0.0)) <= MAX_MAGNITUDE):
            raise ValueError(f"{name} must hold finite lengths > 0")
    if arrays["bias"][1] < 0:
        raise ValueError("negative standard deviation of the bias")
    if float(np.max(arrays["log_gamma_mean"], initial=0.0)) > MAX_LOG_GAMMA:
        raise ValueError(f"log_gamma_mean beyond {MAX_LOG_GAMMA:g} (lengthscales of less than 1e-17 m)")
    drift = float(np.max(np.abs(arrays["position_mean"].astype(np.float64) - arrays["prior_positions"]), initial=0.0))
    allowed = MAX_DRIFT * (position_std + radius)
    if drift > allowed:
        raise ValueError(f"hinges moved up to {drift:.3g} m from where they started (more than {allowed:.3g} m)")
