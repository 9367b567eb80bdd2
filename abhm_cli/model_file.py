"""A model file opened: the ABHM rebuilt from its arrays, its typed metadata, and what publishing
its map needs (the stored settings, the observation record, the frame, the warnings)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.config import Settings, resolve_settings
from abhm_cli.errors import InputError
from abhm_cli.formats.model_meta import ModelMeta
from abhm_cli.formats.model_npz import load_model
from abhm_cli.formats.tiled_model_npz import is_tiled  # hook: tiles (issue 11)
from abhm_cli.model.abhm import ABHM, model_from_arrays
from abhm_cli.observation import BoundsCoverage, Coverage, ObservationRecord
from abhm_cli.publish import NO_RECORD_WARNING, MapRule, frame_warning
from abhm_cli.tiled_model import TiledModel  # hook: tiles (issue 11)


@dataclass
class LoadedModel:
    path: Path
    model: ABHM
    meta: ModelMeta
    arrays: dict[str, np.ndarray]

    @property
    def held_out_scans(self) -> np.ndarray:
        return self.arrays.get("held_out_scans", np.zeros(0, dtype=np.int64))

    @property
    def settings(self) -> Settings:
        return Settings.from_dict(self.meta.settings, source=str(self.path))

    @property
    def observation(self) -> ObservationRecord | None:
        """The record of the cells the training beams observed (None: a schema 1 model has none)."""
        if self.meta.observation is None:
            return None
        return ObservationRecord(self.meta.observation.resolution, self.arrays["observed_runs"])

    @property
    def coverage(self) -> Coverage:
        """What the map counts as observed: the record, or for a schema 1 model the hinges' bounds."""
        record = self.observation
        return record if record is not None else BoundsCoverage(self.meta.bounds)

    @property
    def frame_id(self) -> str | None:
        """The frame of the map (None: a schema 1 model does not say)."""
        return self.meta.frame_id

    def map_settings(self, config: Path | None = None, flags: dict[str, Any] | None = None,
                     labels: dict[str, str] | None = None) -> Settings:
        """The settings that publish this model's map: the build's (stored in the model) < ``config``
        < ABHM_* environment < ``flags``, validated."""
        return resolve_settings(config, flags, base=self.meta.settings, labels=labels)


def open_model(path: Path) -> LoadedModel:
    if is_tiled(path):  # hook: tiles (issue 11): a TiledModel answers what predict / evaluate ask of an ABHM
        tiled = TiledModel(path)
        arrays = {"held_out_scans": tiled.held_out_scans(), "observed_runs": tiled.file.observation().runs}
        return LoadedModel(path, tiled, ModelMeta.from_dict(tiled.meta), arrays)  # type: ignore[arg-type]
    arrays, meta = load_model(path)
    try:
        shape = meta.model
        model = model_from_arrays(arrays, meta.priors, meta.radius, aggregated=shape.aggregated,
                                  learn_positions=shape.learn_positions, learn_lengthscales=shape.learn_lengthscales,
                                  priors_spacing=meta.spacing_of_priors)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise InputError(path, f"corrupt model: {exc}") from None
    return LoadedModel(path, model, meta, arrays)


def map_warnings(loaded: LoadedModel, rule: MapRule) -> list[str]:
    """What a user publishing this model's map must be told: its frame, and a missing record."""
    out = []
    if loaded.frame_id is None:
        out.append(f"{loaded.path}: the model does not record its frame (model schema 1); the map is in the frame "
                   f"of its training poses")
    elif loaded.frame_id != "map":
        out.append(frame_warning(loaded.frame_id))
    if loaded.observation is None:
        what = ("only cells outside the hinges' bounds" + (f" or with a predictive variance above {rule.max_variance:g}"
                if rule.max_variance is not None else " (map.max_variance is off: unexplored space inside may "
                                                      "read free)") + " are unknown")
        out.append(NO_RECORD_WARNING.format(path=loaded.path, what=what))
    return out
