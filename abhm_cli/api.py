"""The Python API: load a model and query it, or build one, from a script or a notebook.

    from abhm_cli import load_model
    m = load_model("maps/run/model.npz")
    p, var = m.predict([[1.0, 2.0], [3.5, -1.0]])     # p is NaN where the map is unknown
    r = m.raster(resolution=0.05)                       # r.occupancy, r.variance, r.free, r.occupied

Everything here gives what the command line writes: ``Model.predict`` is ``abhm predict --points``
(the same numbers, float64), ``Model.raster`` the ``_occupancy.npy`` / ``_variance.npy`` of
``abhm predict`` over the same bounds and resolution, ``Model.write`` all of predict's files and
``build`` is ``abhm build``. Settings are explicit: the ABHM_* environment is not read here.
Errors are ``abhm_cli.errors.AbhmError`` subclasses (``InputError`` for a bad file,
``UsageError`` for a bad setting, ``TrainingInterrupted`` after Ctrl-C, SIGTERM or SIGHUP in
``build``, whose handlers it holds while it runs).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np

from abhm_cli import interrupts, model_file, pipeline
from abhm_cli.config import Settings, flatten, resolve_settings
from abhm_cli.errors import UsageError
from abhm_cli.limits import require_memory
from abhm_cli.observation import ObservationRecord
from abhm_cli.predict import MAX_CELLS, predict_points, predict_raster, published_points, published_tiles
from abhm_cli.publish import MapRule
from abhm_cli.raster import RasterGrid

__all__ = ["Model", "Raster", "SettingsLike", "load_model", "build"]

# A Settings object, a mapping (nested like config.yaml, or dotted keys such as "train.iterations"),
# or the path of a YAML settings file.
SettingsLike = Union[Settings, Mapping[str, Any], str, Path, None]
Bounds = tuple[float, float, float, float]


def _settings(given: SettingsLike, base: Mapping[str, Any] | None = None) -> Settings:
    """Resolve ``given`` over ``base`` (a model's stored settings) or the defaults; validated."""
    if isinstance(given, Settings):
        given = given.to_dict()
    if isinstance(given, (str, Path)):
        return resolve_settings(given, None, environ={}, base=base)
    flags = flatten(given) if given else {}
    return resolve_settings(None, flags, environ={}, base=base)


@dataclass(frozen=True)
class Raster:
    """A map raster as ``abhm predict`` writes it; row 0 is the lowest y, cell (i, j) covers
    [xmin + j res, xmin + (j + 1) res) x [ymin + i res, ymin + (i + 1) res)."""

    grid: RasterGrid
    occupancy: np.ndarray        # (H, W) float32, NaN where unknown (``PREFIX_occupancy.npy``)
    variance: np.ndarray         # (H, W) float32, the model's (``PREFIX_variance.npy``)
    rule: MapRule
    frame_id: str | None

    @property
    def bounds(self) -> Bounds:
        return self.grid.bounds

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    @property
    def free(self) -> np.ndarray:
        """(H, W) bool: the cells the map calls free (known, p <= free_thresh)."""
        return self.rule.classes(self.occupancy)[0]

    @property
    def occupied(self) -> np.ndarray:
        """(H, W) bool: p >= occupied_thresh."""
        return self.rule.classes(self.occupancy)[1]

    @property
    def unknown(self) -> np.ndarray:
        """(H, W) bool: neither free nor occupied."""
        free, occupied = self.rule.classes(self.occupancy)
        return ~free & ~occupied


class Model:
    """A trained map (``model.npz``) with the settings that publish it."""

    def __init__(self, loaded: model_file.LoadedModel, settings: Settings) -> None:
        self._loaded = loaded
        self.settings = settings
        self.rule = MapRule.from_settings(settings.map)

    def __repr__(self) -> str:
        return (f"Model({str(self.path)!r}, hinges={self._loaded.meta.model.hinges}, frame_id={self.frame_id!r}, "
                f"observation={'record' if self.observation is not None else 'none (schema 1)'})")

    @property
    def path(self) -> Path:
        return self._loaded.path

    @property
    def meta(self) -> dict[str, Any]:
        """The model file's metadata (formats/model-npz.md): settings, training statistics, ..."""
        return self._loaded.meta.to_dict()

    @property
    def frame_id(self) -> str | None:
        """The frame of the map (None: the model predates the record of it)."""
        return self._loaded.frame_id

    @property
    def observation(self) -> ObservationRecord | None:
        """The record of what the training beams observed (None: a schema 1 model has none)."""
        return self._loaded.observation

    @property
    def data_bounds(self) -> Bounds:
        """The extent of the training samples: what ``predict`` rasters by default."""
        return self._loaded.meta.raster_bounds

    @property
    def warnings(self) -> list[str]:
        """What ``abhm predict`` would warn about (the frame, a missing observation record)."""
        return model_file.map_warnings(self._loaded, self.rule)

    def with_settings(self, settings: SettingsLike) -> "Model":
        """The same model published with other settings (e.g. ``{"map": {"free_thresh": 0.2}}``)."""
        return Model(self._loaded, _settings(settings, self.settings.to_dict()))

    def predict(self, xy: Any, *, published: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(occupancy, variance) at the points ``xy`` (N, 2), float64, in order. The occupancy is the
        published map's (NaN where unknown, as ``abhm predict --points`` writes it), or with
        ``published=False`` the model's own probability everywhere."""
        points = _points(xy)
        if not published:
            return predict_points(self._loaded.model, points)
        result = published_points(self._loaded.model, points, self.rule, self._loaded.coverage)
        return result.occupancy, result.variance

    def known(self, xy: Any) -> np.ndarray:
        """(N,) bool: which points pass the unknown tests (observed, low variance)."""
        points = _points(xy)
        return published_points(self._loaded.model, points, self.rule, self._loaded.coverage).known

    def raster(self, bounds: Bounds | None = None, resolution: float = 0.05) -> Raster:
        """The map over ``bounds`` (default: ``data_bounds``) at ``resolution`` metres per cell,
        equal to the ``.npy`` rasters ``abhm predict`` writes for the same bounds and resolution."""
        grid = _grid(bounds or self.data_bounds, resolution)
        h, w = grid.shape
        require_memory(h * w * 8, f"a raster of {w} x {h} cells", "use a coarser resolution or smaller bounds",
                       path="resolution")
        occupancy = np.empty((h, w), dtype=np.float32)
        variance = np.empty((h, w), dtype=np.float32)
        for rows, p, v in published_tiles(self._loaded.model, grid, self.rule, self._loaded.coverage):
            occupancy[rows], variance[rows] = p, v
        return Raster(grid, occupancy, variance, self.rule, self.frame_id)

    def write(self, prefix: str | Path, *, resolution: float = 0.05, bounds: Bounds | None = None,
              nav2_mode: str = "trinary", force: bool = False) -> list[Path]:
        """Every file ``abhm predict MODEL -o PREFIX`` writes (images, nav2 map, rasters); their paths."""
        grid = _grid(bounds or self.data_bounds, resolution)
        outputs = predict_raster(self._loaded.model, Path(prefix), grid, nav2_mode=nav2_mode, force=force,
                                 rule=self.rule, observation=self._loaded.coverage, frame_id=self.frame_id)
        return outputs.files


def _points(xy: Any) -> np.ndarray:
    points = np.asarray(xy, dtype=np.float64)
    if points.ndim == 1 and points.shape[0] == 2:
        points = points[None, :]
    if points.ndim != 2 or points.shape[1] != 2:
        raise UsageError("xy", f"expected points of shape (N, 2), not {points.shape}")
    if not np.isfinite(points).all():
        raise UsageError("xy", "points must be finite")
    return points


def _grid(bounds: Sequence[float], resolution: float) -> RasterGrid:
    box = tuple(float(b) for b in bounds)
    if len(box) != 4 or not np.isfinite(box).all() or box[0] >= box[2] or box[1] >= box[3]:
        raise UsageError("bounds", f"expected (xmin, ymin, xmax, ymax) with xmin < xmax and ymin < ymax, "
                                   f"not {bounds!r}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise UsageError("resolution", f"must be a finite number of metres > 0, not {resolution!r}")
    grid = RasterGrid(box, float(resolution))
    if grid.cells > MAX_CELLS:
        raise UsageError("resolution", f"a raster of {grid.cells:,} cells is more than {MAX_CELLS:,}")
    return grid


def load_model(path: str | Path, settings: SettingsLike = None) -> Model:
    """Open ``model.npz``; ``settings`` (over those stored in the model) choose how its map is
    published: the ``map`` section (thresholds, unknown tests)."""
    loaded = model_file.open_model(Path(path))
    return Model(loaded, _settings(settings, loaded.meta.settings))


def build(logs: str | Path | Sequence[str | Path], out_dir: str | Path, settings: SettingsLike = None, *,
          force: bool = False, resume: bool = False) -> Model:
    """``abhm build LOGS -o OUT_DIR`` with ``settings`` over the defaults (no environment, no
    progress bar); the trained model, loaded. ``resume`` continues an interrupted build with its
    stored settings (only ``train.iterations`` and ``train.threads`` may change, as on the command line)."""
    paths = [Path(logs)] if isinstance(logs, (str, Path)) else [Path(p) for p in logs]
    out = Path(out_dir)
    base = pipeline.stored_settings(out) if resume else None
    resolved = _settings(settings, base)
    with interrupts.installed():
        result = pipeline.build(paths, out, resolved, force=force, resume=resume)
    return load_model(result.model_path)
