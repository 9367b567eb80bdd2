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


# -- the fault-injection suite (tests/test_faults_*.py) ---------------------------------------
# A tiny world and a model of it, made once per session: 6 x 5 m, 20 scans of 61 beams, a
# 1 m hinge grid, 20 training steps. Small enough that every abhm run on it is dominated by imports.
FAULT_FAST = ["--iterations", "20", "--hinge-spacing", "1.0", "--batch-size", "256", "--threads", "1"]


@pytest.fixture(scope="session")
def fault_world(tmp_path_factory) -> Path:
    from click.testing import CliRunner

    from abhm_cli.cli import main

    out = tmp_path_factory.mktemp("fault_world") / "w.log"
    result = CliRunner().invoke(main, ["simulate", "-o", str(out), "--width", "6", "--height", "5", "--scans", "20",
                                       "--beams", "61", "--seed", "4"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="session")
def fault_model(fault_world: Path, tmp_path_factory) -> Path:
    """model.npz of a build of ``fault_world`` with a hold-out (so every meta field is set)."""
    from click.testing import CliRunner

    from abhm_cli.cli import main

    out = tmp_path_factory.mktemp("fault_model") / "m"
    result = CliRunner().invoke(main, ["build", str(fault_world), "-o", str(out), *FAULT_FAST,
                                       "--holdout", "blocks:0.2:5"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return out / "model.npz"
