from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"
GOLDEN = REPO / "formats" / "samples"


@pytest.fixture
def shared_data() -> Path:
    """The real logs in ../shared/data; tests that need them skip when a clone lacks them."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA} (only in the development checkout)")
    return SHARED_DATA


@pytest.fixture
def golden() -> Path:
    return GOLDEN


@pytest.fixture(scope="module")
def baseline_world() -> dict:
    """A small simulated rooms world for the HM / BHM baselines: training points from its scans,
    test points from its ground truth."""
    from abhm_cli.config import SampleSettings
    from abhm_cli.model.build import hinge_bounds
    from abhm_cli.samples import build_samples
    from abhm_cli.simulate import SimulationSettings, simulate

    sim = simulate(SimulationSettings(width=10, height=7, scans=30, seed=2))
    samples = build_samples(iter(sim.scans), SampleSettings(free_per_metre=0.5))
    points = samples.materialise(0)
    test_xy, test_y = sim.truth.sample_points(4000, 1, observed_only=True)
    return {"xy": points.xy, "y": points.occupied, "scan": points.scan,
            "bounds": hinge_bounds(samples.extent_points(), 1.0),
            "test_xy": test_xy, "test_y": test_y.astype("int64")}
