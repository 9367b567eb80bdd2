"""Fault injection: memory and work bounds. The budget counts the process's resource limits
(``ulimit -v`` / RLIMIT_AS, ``ulimit -d`` / RLIMIT_DATA) as well as ABHM_MEMORY_LIMIT; the estimates
count every setting that multiplies work (aggregated kernels, the batch, the candidate hinges); and
a model file cannot ask predict for more work than its own hinges and settings back: its data
bounds, radii, priors and observation grid must agree with them (exit 3 naming the field)."""

from __future__ import annotations

import io
import json
import math
import os
import resource
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from abhm_cli.observation import ObservationRecord
from abhm_cli.raster import RasterGrid
from tests.conftest import FAULT_FAST
from tests.faults import ABHM, error_line, invoke, listing


def _limited(limit: int, size: int) -> Any:
    def apply() -> None:
        resource.setrlimit(limit, (size, size))
    return apply


def _in_child(args: list[Any], limit: int, size: int, env: dict[str, str] | None = None,
              timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([*ABHM, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          preexec_fn=_limited(limit, size), env={**os.environ, **(env or {})})


LIMITS = [(resource.RLIMIT_AS, "ulimit -v", "VmSize"), (resource.RLIMIT_DATA, "ulimit -d", "VmData")]


@pytest.mark.parametrize("limit,name,used", LIMITS, ids=["RLIMIT_AS", "RLIMIT_DATA"])
def test_the_budget_counts_the_resource_limits(limit: int, name: str, used: str) -> None:
    # what the process holds is read first: it only grows, so the budget computed after is at most
    # the limit less it
    code = (f"from abhm_cli import limits; held = limits._status_bytes({used!r}); budget, source = limits._budget(); "
            "print(held, budget, limits._meminfo_available(), source)")
    size = 3 << 30
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            preexec_fn=_limited(limit, size), env={k: v for k, v in os.environ.items()
                                                                   if k != "ABHM_MEMORY_LIMIT"})
    assert result.returncode == 0, result.stderr
    held, budget, free, source = result.stdout.split(maxsplit=3)
    assert 0 < int(budget) <= size - int(held)
    if int(free) > size:
        assert source.strip() == name


@pytest.mark.parametrize("limit,name,used", LIMITS, ids=["RLIMIT_AS", "RLIMIT_DATA"])
def test_a_build_over_the_ulimit_is_refused_naming_the_setting(fault_world: Path, tmp_path: Path, limit: int,
                                                               name: str, used: str) -> None:
    # 300,000 free points a beam: 362 M samples, 2.7 GB of training arrays, under a 2 GB limit (the
    # interpreter and torch hold part of it). Without the limit counted, torch's allocator fails
    # mid-training (exit 1).
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "ABHM_MEMORY_LIMIT"}
    result = subprocess.run([*ABHM, "build", str(fault_world), "-o", str(out), *FAULT_FAST, "--config",
                             str(_config(tmp_path, {"samples": {"min_free_per_beam": 300_000}}))],
                            capture_output=True, text=True, timeout=240, preexec_fn=_limited(limit, 2 << 30), env=env)
    assert result.returncode == 2, result.stderr
    line = error_line(result)
    assert line.startswith("Error: training on 361,501,205 samples would need 2.7 GB, more than the "), line
    assert "samples.min_free_per_beam" in line, line
    from abhm_cli.limits import _meminfo_available

    if (_meminfo_available() or 0) > 2 << 30:  # the limit, not the free RAM, is what refuses it
        assert f"available ({name})" in line, line
    assert not out.exists()


def _config(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_aggregated_kernels_are_counted_in_the_training_estimate(fault_world: Path, tmp_path: Path) -> None:
    # 32 kernels of up to 2 m on every hinge: every point of the batch (all 2,855 samples) pairs with
    # every hinge, each with 32 kernels, 161 MB a step: refused before training, not by the allocator.
    out = tmp_path / "out"
    config = _config(tmp_path, {"model": {"aggregation_lengthscales": [2.0 - i / 32 for i in range(32)]}})
    result = invoke("build", fault_world, "-o", out, "--iterations", "20", "--hinge-spacing", "1.0", "--threads", "1",
                    "--config", config, env={"ABHM_MEMORY_LIMIT": "100M"})
    assert result.exit_code == 2, result.output
    line = error_line(result)
    assert line.startswith("Error: a training step (2,855 points x up to ") and " x 32 kernels) would need " in line
    assert line.endswith("use a smaller train.batch_size or model.cutoff, fewer or shorter "
                         "model.aggregation_lengthscales"), line
    assert not out.exists()


def test_a_thousand_aggregated_lengthscales_are_refused_by_their_range(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    config = _config(tmp_path, {"model": {"aggregation_lengthscales": [0.5] * 1000}})
    result = invoke("build", fault_world, "-o", out, *FAULT_FAST, "--config", config, env={"ABHM_MEMORY_LIMIT": "1G"})
    assert result.exit_code == 2, result.output
    assert error_line(result) == (f"Error: {config}: model.aggregation_lengthscales must be at most 32 values, each "
                                  ">= 0.001 and <= 100000, not 1000 values")
    assert not out.exists()


def test_threads_beyond_the_cpus_run_as_many_as_there_are(tmp_path: Path) -> None:
    import torch

    from abhm_cli.config import TrainSettings
    from tests.test_train import trainer, wall_points

    t = trainer(tmp_path, wall_points(), iterations=5)
    t.settings = TrainSettings(iterations=5, batch_size=256, threads=1024)
    with t.running(prefetch=False):
        assert torch.get_num_threads() <= len(os.sched_getaffinity(0))


# -- the model file: what sizes predict's work is bounded by the model's own hinges and settings --
def _entries(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.asarray(array))
    return buffer.getvalue()


def _array(entries: dict[str, bytes], name: str) -> np.ndarray:
    return np.load(io.BytesIO(entries[f"{name}.npy"]), allow_pickle=False)


def _rewrite(src: Path, dst: Path, change: Any) -> Path:
    """``src`` with ``change(meta, arrays)`` applied (both edited in place)."""
    entries = _entries(src)
    meta = json.loads(str(_array(entries, "meta")))
    arrays = {name[:-4]: _array(entries, name[:-4]) for name in entries if name != "meta.npy"}
    change(meta, arrays)
    out = {f"{name}.npy": _npy(value) for name, value in arrays.items()}
    out["meta.npy"] = _npy(np.array(json.dumps(meta)))
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in out.items():
            archive.writestr(name, data)
    return dst


def _predicted(model: Path, tmp_path: Path, *flags: str) -> Any:
    return invoke("predict", model, "-o", tmp_path / "pred" / "map", "--resolution", "0.5", *flags)


def _refused(model: Path, tmp_path: Path, fragment: str) -> str:
    result = _predicted(model, tmp_path)
    assert result.exit_code == 3, result.output
    line = error_line(result)
    assert line.startswith(f"Error: {model}: corrupt model: ") and fragment in line, line
    assert not (tmp_path / "pred").exists()
    return line


def _widen(meta: dict, half: float) -> None:
    margin = meta["settings"]["model"]["bounds_margin"]
    meta["data_bounds"] = [-half, -half, half, half]
    meta["bounds"] = [-half - margin, -half - margin, half + margin, half + margin]


MODEL_CASES: list[tuple[str, Any, str]] = [
    # data bounds far beyond the hinges: a default raster of 16 M cells at 0.5 m, 1.6 G at 0.05 m
    ("data bounds of 2 km", lambda m, a: _widen(m, 1000.0), "data_bounds [-1000.0, -1000.0, 1000.0, 1000.0] reach "
                                                           "beyond the hinges"),
    ("data bounds of 200 km", lambda m, a: _widen(m, 1e5), "reach beyond the hinges"),
    ("data bounds past 100 km", lambda m, a: _widen(m, 2e5), "more than 100000 m from the origin"),
    ("data bounds without their bounds", lambda m, a: m.__setitem__("data_bounds", [-1e3, -1e3, 1e3, 1e3]),
     "are not data_bounds [-1000.0, -1000.0, 1000.0, 1000.0] widened by the stored model.bounds_margin"),
    ("bounds widened", lambda m, a: m.__setitem__("bounds", [v * 100 for v in m["bounds"]]), "bounds ["),
    ("a tiny observation grid", lambda m, a: (m["observation"].__setitem__("resolution", 1e-9),
                                              m["settings"]["observation"].__setitem__("resolution", 1e-9)),
     "stored settings: observation.resolution must be >= 0.001 and <= 10, not 1e-09"),
    ("an observation grid other than the settings'", lambda m, a: m["observation"].__setitem__("resolution", 1e-9),
     "observation.resolution 1e-09 is not the stored observation.resolution 0.05"),
    ("hinge radii grown", lambda m, a: (a.__setitem__("hinge_radius", a["hinge_radius"] * 1e4),
                                        m.__setitem__("radius", m["radius"] * 1e4)),
     "is more than the"),
    ("one hinge radius grown", lambda m, a: a["hinge_radius"].__setitem__(-1, m["radius"]),  # a surface hinge's
     "hinge_radius is not "),
    ("a radius beyond the settings'", lambda m, a: m.__setitem__("radius", 1e12), "radius 1000000000000.0 is more than"),
    ("hinge spacings of no setting", lambda m, a: a.__setitem__("hinge_spacing", a["hinge_spacing"] * 3),
     "hinge_spacing holds spacings other than the stored settings'"),
    ("hinges outside their bounds", lambda m, a: (a.__setitem__("prior_positions", a["prior_positions"] + 500),
                                                  a.__setitem__("position_mean", a["position_mean"] + 500)),
     "prior_positions lie outside the hinges' bounds"),
    ("priors of other settings", lambda m, a: m["priors"].__setitem__("weight_var", 1e-300),
     "priors.weight_var 1e-300 is not the 100.0 the stored settings give"),
    ("a prior lengthscale of 1e308", lambda m, a: m["priors"].__setitem__("lengthscale", 1e308),
     "priors.lengthscale 1e+308 is not the"),
    ("kernels of other settings", lambda m, a: m["model"].__setitem__("learn_positions", False),
     "model.learn_positions False is not the True the stored settings give"),
    ("steps beyond the iterations", lambda m, a: m["training"].__setitem__("steps", 10**7),
     "training.steps 10000000 is more than the stored train.iterations 20"),
    ("priors spacing of other settings", lambda m, a: m.__setitem__("priors_spacing", 1e-6),
     "priors_spacing 1e-06 is not the stored model.hinge_spacing 1.0"),
]


@pytest.mark.parametrize("name,change,fragment", MODEL_CASES, ids=[c[0] for c in MODEL_CASES])
def test_a_model_cannot_ask_for_work_its_hinges_and_settings_do_not_back(
        fault_model: Path, tmp_path: Path, name: str, change: Any, fragment: str) -> None:
    _refused(_rewrite(fault_model, tmp_path / "t.npz", change), tmp_path, fragment)


def test_the_untampered_rewrite_predicts(fault_model: Path, tmp_path: Path) -> None:
    result = _predicted(_rewrite(fault_model, tmp_path / "t.npz", lambda m, a: None), tmp_path)
    assert result.exit_code == 0, result.output
    assert len(listing(tmp_path / "pred")) == 9


def _fine_record(meta: dict, arrays: dict) -> None:
    """An observation record of 1 mm cells (the finest a build makes): 6 x 5 m observed, one run a row."""
    rows = np.arange(0, 5000, dtype=np.int32)
    runs = np.stack([rows, np.zeros_like(rows), np.full_like(rows, 6000)], axis=1)
    arrays["observed_runs"] = runs
    meta["settings"]["observation"]["resolution"] = 0.001
    meta["observation"].update(resolution=0.001, runs=int(runs.shape[0]), cells=int(runs.shape[0]) * 6000,
                               area_m2=30.0)


def test_a_fine_record_predicts_a_coarse_raster_within_the_budget(fault_model: Path, tmp_path: Path) -> None:
    # 20 m cells over 40 km: each raster cell spans 20,000 record rows. The observed share of each was
    # computed over every (record row, raster column) pair: 1.6 GB a raster row, past any budget.
    model = _rewrite(fault_model, tmp_path / "fine.npz", _fine_record)
    out = tmp_path / "pred" / "map"
    result = _in_child(["predict", model, "-o", out, "--resolution", "20", "--bounds", "-20000,-20000,20000,20000"],
                       resource.RLIMIT_AS, 4 << 30, env={"ABHM_MEMORY_LIMIT": "2G"})
    assert result.returncode == 0, result.stderr
    occupancy = np.load(tmp_path / "pred" / "map_occupancy.npy")
    assert occupancy.shape == (2000, 2000)
    known = ~np.isnan(occupancy)
    assert known.sum() == 0  # 30 m^2 observed of each 400 m^2 cell: below map.min_observed_fraction


def test_observed_shares_of_a_fine_record_stay_within_bounded_memory() -> None:
    import tracemalloc

    rows = np.arange(0, 1000, dtype=np.int32)   # 1 m of 1 mm rows, each observed over 20 km
    record = ObservationRecord(0.001, np.stack([rows, np.zeros_like(rows), np.full_like(rows, 20_000_000)], axis=1))
    grid = RasterGrid((0.0, 0.0, 20000.0, 10.0), 10.0)
    tracemalloc.start()
    shares = record.fractions(grid)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 32 << 20, peak
    np.testing.assert_allclose(shares, np.full((1, 2000), 0.1), rtol=1e-6)


@pytest.mark.parametrize("cell,res,origin,extent", [(0.001, 0.037, (0.013, -0.02), 0.6), (0.5, 0.07, (-0.31, 0.11), 3.0),
                                                    (0.05, 0.05, (0.0, 0.0), 3.0), (0.2, 0.2, (0.1, 0.1), 3.0)])
def test_observed_shares_are_exact_at_any_pair_of_resolutions(cell: float, res: float, origin: tuple[float, float],
                                                              extent: float) -> None:
    rng = np.random.default_rng(7)
    n = int(extent / cell)
    cells = {(int(r), int(c)) for r, c in rng.integers(-n // 4, n, size=(max(20, n * n // 5), 2))} \
        if n < 400 else {(r, c) for r in range(-5, 3 * n // 4) for c in range(-3, n // 2 + (r % 7))}
    record = ObservationRecord.from_cells(cell, cells)
    grid = RasterGrid((origin[0], origin[1], origin[0] + extent, origin[1] + extent), res)
    shares = record.fractions(grid)
    h, w = grid.shape
    expected = np.zeros((h, w))
    for r, c0, c1 in record.runs.tolist():   # each run's rectangle against each raster cell, directly
        x0, x1, y0, y1 = c0 * cell, c1 * cell, r * cell, (r + 1) * cell
        for i in range(max(0, math.floor((y0 - origin[1]) / res)), min(h, math.floor((y1 - origin[1]) / res) + 1)):
            oy = min(y1, origin[1] + (i + 1) * res) - max(y0, origin[1] + i * res)
            for j in range(max(0, math.floor((x0 - origin[0]) / res)), min(w, math.floor((x1 - origin[0]) / res) + 1)):
                ox = min(x1, origin[0] + (j + 1) * res) - max(x0, origin[0] + j * res)
                if ox > 0 and oy > 0:
                    expected[i, j] += ox * oy / (res * res)
    np.testing.assert_allclose(shares, np.clip(expected, 0, 1), atol=1e-5)
    for start in (0, 3, h // 2):   # a row's share does not depend on the rows asked for
        np.testing.assert_array_equal(record.fractions(grid, slice(start, start + 5)), shares[start:start + 5])
