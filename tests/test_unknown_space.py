"""Issue 12's bar on a simulated world: unexplored space reads unknown, observed free space reads free,
on the nav2 map as map_server loads it, and evaluate scores the same map.

Bar: at least 95 % of the cells more than 0.5 m from anything the lidar saw read unknown, and at
least 90 % of the observed free cells more than 0.15 m from a wall read free. The world (14 x 10 m,
60 scans) leaves rooms unvisited; 120 training steps keep the test quick (the figures at the
default 3000 steps on the full-size worlds: benchmarks/results/unknown_space.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
import torch
from PIL import Image

from abhm_cli import map_evaluation, map_metrics
from abhm_cli.cli import main
from abhm_cli.formats.ground_truth import load_ground_truth
from abhm_cli.formats.nav2 import read_nav2_map
from abhm_cli.model_file import open_model
from abhm_cli.predict import published_tiles, raster_tiles
from abhm_cli.publish import MapRule


def invoke(*args: object):
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("unknown")
    log = folder / "w.log"
    invoke("simulate", "-o", log, "--width", "14", "--height", "10", "--scans", "60", "--seed", "2")
    invoke("build", log, "-o", folder / "m", "--iterations", "120")
    model = folder / "m" / "model.npz"
    truth = load_ground_truth(folder / "w_truth.npz")
    raster = map_evaluation.map_raster(open_model(model).meta.raster_bounds, 0.05, truth)
    invoke("predict", model, "-o", folder / "map", "--bounds", ",".join(map(repr, raster.bounds)))
    return {"folder": folder, "log": log, "model": model, "truth": truth, "raster": raster}


def nav2_figures(world: dict) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(unknown_far, free_clear, free, far) of the nav2 map as map_server loads it."""
    cells, meta = read_nav2_map(world["folder"] / "map_nav2.yaml")
    assert cells.shape == world["raster"].shape and (meta["occupied_thresh"], meta["free_thresh"]) == (0.65, 0.196)
    free, occupied = cells == 0.0, cells == 1.0
    scorer = map_evaluation.MapScorer(world["raster"], None, world["truth"])
    far = map_metrics.erode_disc(~scorer.truth_observed & scorer.truth_inside, 0.5 / 0.05) & scorer.truth_inside
    unknown_far = map_metrics.unexplored_unknown(free, occupied, scorer.truth_observed, scorer.truth_inside, 0.05)
    free_clear = map_metrics.clear_free(free, scorer.truth_occupied, scorer.truth_observed, 0.05)
    return unknown_far, free_clear, free, far


def test_the_nav2_map_never_calls_unexplored_space_free(world: dict) -> None:
    unknown_far, free_clear, free, far = nav2_figures(world)
    assert far.sum() > 1000                                             # rooms the robot never saw
    assert unknown_far >= 0.95 and free_clear >= 0.90, (unknown_far, free_clear)
    assert not (free & far).any()                                       # not one unexplored cell reads free
    raster = world["raster"]
    scorer = map_evaluation.MapScorer(raster, None, world["truth"])
    # whatever the model's base rate: one whose bias reads free (as abhm's learned bias did before 0.2)
    # fails the first bar without the unknown tests, and passes it with them
    model = open_model(world["model"])
    with torch.no_grad():
        model.model.bias_mean.fill_(math.log(0.02 / 0.98))
    p = np.vstack([tile for _, tile, _ in raster_tiles(model.model, raster)])
    bare_free, bare_occupied = MapRule().classes(p)
    assert map_metrics.unexplored_unknown(bare_free, bare_occupied, scorer.truth_observed, scorer.truth_inside,
                                          0.05) < 0.5
    published = np.vstack([tile for _, tile, _ in published_tiles(model.model, raster, MapRule(), model.coverage)])
    assert map_metrics.unexplored_unknown(*MapRule().classes(published), scorer.truth_observed,
                                          scorer.truth_inside, 0.05) >= 0.95


def test_the_published_files_agree_and_evaluate_scores_the_same_map(world: dict, tmp_path: Path) -> None:
    folder = world["folder"]
    occupancy = np.load(folder / "map_occupancy.npy")
    free, occupied = MapRule().classes(occupancy)
    cells, _ = read_nav2_map(folder / "map_nav2.yaml")
    assert np.array_equal(free, cells == 0.0) and np.array_equal(occupied, cells == 1.0)
    summary = json.loads((folder / "map_raster.json").read_text())
    assert summary["cells"] == {"free": int(free.sum()), "occupied": int(occupied.sum()),
                                "unknown": int(occupancy.size - free.sum() - occupied.sum())}
    grey = np.asarray(Image.open(folder / "map.png"))[::-1]
    assert (grey[np.isnan(occupancy)] == 205).all()
    invoke("evaluate", world["model"], "--ground-truth", folder / "w_truth.npz", "-o", tmp_path / "r")
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    figures = report["results"][0]["map"]
    assert (figures["free_cells"], figures["occupied_cells"]) == (int(free.sum()), int(occupied.sum()))
    assert (figures["unknown_far"], figures["free_clear"]) == pytest.approx(nav2_figures(world)[:2])
    assert report["map"]["publish"]["free_thresh"] == 0.25 and "unknown_far" in report["map"]["definitions"]
