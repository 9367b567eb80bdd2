"""The same scans through every container give the same samples (issue: parity)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from abhm_cli.config import Settings
from abhm_cli.inputs import describe_inputs, load_samples
from abhm_cli.samples import SampleStats

INTEL_CONTAINERS = ["intel_gfs.bag", "intel_gfs_db3", "intel_gfs_mcap", "intel_gfs_mcap/intel_gfs_mcap.mcap"]


def occupied(path: Path, max_range: float) -> np.ndarray:
    settings = Settings()
    settings.samples.max_range = max_range
    points = load_samples(describe_inputs([path]), settings, SampleStats()).points
    return points.select(points.occupied == 1).xy


@pytest.mark.parametrize("max_range", [40.0, 8.0])
def test_intel_occupied_samples_identical_in_every_container(shared_data: Path, max_range: float) -> None:
    intel = shared_data / "intel"
    reference = occupied(intel / "intel.gfs.log", max_range)
    assert reference.shape[0] > 10_000
    for name in INTEL_CONTAINERS:
        other = occupied(intel / name, max_range)
        assert other.shape == reference.shape, name
        # Same points, maybe in another scan order (ROS logs are read in stamp order). Ranges are
        # float32 in the messages and decimal text in CARMEN: every point has its twin within 0.1 mm.
        distance, twin = cKDTree(other).query(reference)
        assert distance.max() < 1e-4, name
        assert np.unique(twin).shape[0] == reference.shape[0], name
