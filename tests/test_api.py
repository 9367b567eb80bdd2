"""The Python API gives what the command line writes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import abhm_cli
from abhm_cli.cli import main
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.csv_points import read_predictions, write_query_points
from tests.conftest import REPO


def invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_the_package_imports_light_and_exports_the_api() -> None:
    code = "import sys, abhm_cli; assert 'torch' not in sys.modules; print(sorted(abhm_cli.__all__))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert {"load_model", "build", "Model", "Raster", "Settings", "MapRule"} <= set(eval(out.stdout))
    assert abhm_cli.load_model is abhm_cli.api.load_model
    with pytest.raises(AttributeError):
        abhm_cli.no_such_thing  # noqa: B018


def test_predict_equals_the_cli_points(fault_model: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xy = np.concatenate([rng.uniform(-1, 7, (400, 2)), [[-30.0, 40.0]]])
    write_query_points(tmp_path / "q.csv", xy)
    assert invoke("predict", fault_model, "--points", tmp_path / "q.csv", "-o", tmp_path / "p.csv").exit_code == 0
    cli_xy, cli_p, cli_v = read_predictions(tmp_path / "p.csv")
    m = abhm_cli.load_model(fault_model)
    p, var = m.predict(xy)
    assert p.dtype == var.dtype == np.float64 and p.shape == var.shape == (len(xy),)
    np.testing.assert_allclose(p, cli_p, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(var, cli_v, atol=1e-5)
    assert np.isnan(p).any() and (~np.isnan(p)).any() and np.isnan(p[-1])  # nobody looked at (-30, 40)
    raw, _ = m.predict(xy, published=False)
    assert not np.isnan(raw).any() and np.array_equal(raw[~np.isnan(p)], p[~np.isnan(p)])
    # published where known, or where it reads occupied anyway
    assert np.array_equal(~np.isnan(p), m.known(xy) | (raw >= m.rule.occupied_thresh))
    assert m.predict([1.0, 1.0])[0].shape == (1,)


def test_raster_equals_the_cli_rasters(fault_model: Path, tmp_path: Path) -> None:
    bounds = (0.0, 0.5, 5.0, 4.0)
    assert invoke("predict", fault_model, "-o", tmp_path / "map", "--resolution", "0.1", "--bounds",
                  ",".join(map(str, bounds))).exit_code == 0
    m = abhm_cli.load_model(fault_model)
    r = m.raster(bounds, 0.1)
    assert r.shape == (35, 50) and r.frame_id == "map" and r.bounds == bounds
    np.testing.assert_array_equal(r.occupancy, np.load(tmp_path / "map_occupancy.npy"))
    np.testing.assert_array_equal(r.variance, np.load(tmp_path / "map_variance.npy"))
    assert (r.free | r.occupied | r.unknown).all() and not (r.free & r.occupied).any()
    stricter = m.with_settings({"map": {"free_thresh": 0.05}}).raster(bounds, 0.1)
    assert stricter.free.sum() < r.free.sum()
    files = m.write(tmp_path / "again" / "map", resolution=0.1, bounds=bounds)
    assert len(files) == 9 and all(f.exists() for f in files)


def test_build_takes_settings(fault_world: Path, tmp_path: Path) -> None:
    m = abhm_cli.build(fault_world, tmp_path / "b", {"train": {"iterations": 15, "batch_size": 256},
                                                     "model.hinge_spacing": 1.0, "train.threads": 1})
    assert isinstance(m, abhm_cli.Model) and m.meta["training"]["steps"] == 15
    assert m.settings.model.hinge_spacing == 1.0 and m.observation is not None and m.frame_id == "map"
    again = abhm_cli.build([fault_world], tmp_path / "c", abhm_cli.Settings.from_dict(
        {"train": {"iterations": 15, "batch_size": 256, "threads": 1}, "model": {"hinge_spacing": 1.0}}))
    np.testing.assert_array_equal(again.predict([[1, 1]])[0], m.predict([[1, 1]])[0])  # the same seed: the same map


def test_api_errors_are_abhm_errors(fault_model: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        abhm_cli.load_model(tmp_path / "missing.npz")
    with pytest.raises(UsageError, match="map.free_thresh"):
        abhm_cli.load_model(fault_model, {"map": {"free_thresh": 0.96}})
    m = abhm_cli.load_model(fault_model)
    with pytest.raises(UsageError, match="shape"):
        m.predict(np.zeros((3, 3)))
    with pytest.raises(UsageError, match="bounds"):
        m.raster((1, 1, 0, 0))
