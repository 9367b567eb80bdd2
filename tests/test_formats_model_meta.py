"""The typed model metadata (abhm_cli/formats/model_meta.py) keeps formats/model-npz.md's JSON as it is."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from abhm_cli.formats.model_meta import SCHEMA_VERSION, ModelMeta, check_meta
from abhm_cli.formats.model_npz import load_model


def raw_meta(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["meta"]))


def test_a_schema_1_file_reads_back_as_it_was(golden: Path) -> None:
    raw = raw_meta(golden / "model_v0.1_tiny.npz")
    meta = ModelMeta.from_dict(raw)
    assert meta.schema_version == 1 and meta.frame_id is None and meta.observation is None
    assert meta.priors_spacing is None and meta.spacing_of_priors == raw["settings"]["model"]["hinge_spacing"]
    assert meta.holdout is not None and meta.held_out == raw["holdout"]["scans"] == 5
    assert meta.raster_bounds == tuple(raw["data_bounds"]) and meta.bounds == tuple(raw["bounds"])
    assert meta.to_dict() == raw


def test_what_a_build_writes_reads_back_key_for_key(fault_model: Path) -> None:
    raw = raw_meta(fault_model)
    assert raw["schema_version"] == SCHEMA_VERSION
    _, meta = load_model(fault_model)
    assert meta.to_dict() == raw
    assert set(raw) == {"schema_version", "abhm_version", "settings", "priors", "radius", "priors_spacing", "bounds",
                        "data_bounds", "inputs", "seed", "holdout", "model", "training", "observation", "frame_id"}
    assert meta.observation is not None and meta.observation.cells == raw["observation"]["cells"]
    assert meta.model.hinges == raw["model"]["hinges"] and meta.training.steps == raw["training"]["steps"]
    check_meta(meta.to_dict())
