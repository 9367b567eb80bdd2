from __future__ import annotations

import math

import numpy as np
import pytest

from abhm_cli import map_metrics
from abhm_cli.formats.ground_truth import Door
from abhm_cli.formats.nav2 import write_nav2_map
from abhm_cli.map_metrics import (dilate4, door_passable, doors_passable, erode_disc, occupied_iou,
                                  trinary_classes, wall_scores)
from abhm_cli.raster import RasterGrid


def test_dilate4_grows_a_diamond() -> None:
    seed = np.zeros((7, 7), dtype=bool)
    seed[3, 3] = True
    rows, cols = np.indices(seed.shape)
    np.testing.assert_array_equal(dilate4(seed, 2), np.abs(rows - 3) + np.abs(cols - 3) <= 2)
    np.testing.assert_array_equal(dilate4(seed, 0), seed)


def test_a_thick_band_around_a_thin_wall() -> None:
    reference = np.zeros((10, 10), dtype=bool)
    reference[:, 5] = True                       # a one-cell wall
    band = np.zeros_like(reference)
    band[:, 3:9] = True                          # columns 3..8: 3..7 lie within 2 steps of the wall
    scores = wall_scores(band, reference)
    assert scores.precision == pytest.approx(50 / 60) and scores.recall == 1.0
    assert (scores.map_cells, scores.reference_cells, scores.area_ratio) == (60, 10, 6.0)
    beside = np.zeros_like(reference)
    beside[:, 7] = True                          # 2 cells off: precise (0.1 m) but recalls nothing (0.05 m)
    assert (wall_scores(beside, reference).precision, wall_scores(beside, reference).recall) == (1.0, 0.0)
    shifted = np.zeros_like(reference)
    shifted[:, 6] = True
    assert wall_scores(shifted, reference).recall == 1.0
    assert wall_scores(shifted, reference).to_dict()["area_ratio"] == 1.0


def test_empty_maps_give_nan() -> None:
    empty = np.zeros((4, 4), dtype=bool)
    wall = np.eye(4, dtype=bool)
    assert math.isnan(wall_scores(empty, wall).precision) and wall_scores(empty, wall).recall == 0.0
    assert math.isnan(wall_scores(wall, empty).recall) and math.isnan(wall_scores(wall, empty).area_ratio)
    with pytest.raises(ValueError, match="differ"):
        wall_scores(empty, np.zeros((4, 5), dtype=bool))


def test_iou_over_the_cells_considered() -> None:
    truth = np.zeros((4, 4), dtype=bool)
    truth[0] = True
    mapped = np.zeros_like(truth)
    mapped[:2] = True
    assert occupied_iou(mapped, truth) == 0.5
    where = np.zeros_like(truth)
    where[0, :2] = True
    where[1, :1] = True
    assert occupied_iou(mapped, truth, where) == pytest.approx(2 / 3)
    assert math.isnan(occupied_iou(np.zeros_like(truth), np.zeros_like(truth)))


def test_trinary_classes_read_the_map_as_the_nav2_writer_does(tmp_path) -> None:
    p = np.array([[0.0, 0.196, 0.1961, 0.5, 0.6499, 0.65, 1.0, np.nan]])
    free, occupied = trinary_classes(p)
    assert free.tolist() == [[True, True, False, False, False, False, False, False]]
    assert occupied.tolist() == [[False, False, False, False, False, True, True, False]]
    image = write_nav2_map(tmp_path / "m.yaml", p, 0.05, (0.0, 0.0))
    pixels = np.frombuffer(image.read_bytes()[-p.size:], dtype=np.uint8)
    assert ((pixels == 254) == free.ravel()).all() and ((pixels == 0) == occupied.ravel()).all()


def test_erosion_by_a_disc() -> None:
    free = np.zeros((15, 15), dtype=bool)
    free[3:12, 3:12] = True                      # a 9 x 9 free square
    safe = erode_disc(free, 2.0)
    np.testing.assert_array_equal(np.argwhere(safe).min(axis=0), [5, 5])
    np.testing.assert_array_equal(np.argwhere(safe).max(axis=0), [9, 9])
    corner = free.copy()
    corner[4, 4] = False                         # within 2 cells of (5, 5)? sqrt(2) -> yes
    assert not erode_disc(corner, 2.0)[5, 5] and erode_disc(corner, 1.0)[5, 5]
    edge = np.ones((5, 5), dtype=bool)           # off the raster is not free
    assert erode_disc(edge, 1.0).sum() == 9


RES = 0.05
RASTER = RasterGrid((0.0, 0.0, 4.0, 3.0), RES)        # 60 rows x 80 columns


def _wall_with_doors(*openings: tuple[float, float]) -> tuple[np.ndarray, list[Door]]:
    """Free space split by a vertical wall x in [1.9, 2.1) with openings (y0, y1)."""
    free = np.ones(RASTER.shape, dtype=bool)
    free[:, 38:42] = False
    doors = []
    for y0, y1 in openings:
        free[round(y0 / RES): round(y1 / RES), 38:42] = True
        doors.append(Door((2.0, (y0 + y1) / 2), (1.0, 0.0), y1 - y0, 0.2))
    return free, doors


def test_an_open_and_a_closed_door() -> None:
    free, doors = _wall_with_doors((0.5, 1.3), (1.8, 2.6))
    assert doors_passable(free, RASTER, doors) == [True, True]
    closed = free.copy()
    closed[40:46, 38:42] = False                  # a 0.3 m obstacle in the second doorway: 0.2 and 0.3 m either side
    assert doors_passable(closed, RASTER, doors) == [True, False]
    unknown = free.copy()
    unknown[10:26, 36:44] = False                 # the first door unknown (not free) across its whole width
    assert doors_passable(unknown, RASTER, doors) == [False, True]


def test_a_thick_wall_band_closes_a_door() -> None:
    free, doors = _wall_with_doors((1.0, 1.75))    # 0.75 m opening
    assert doors_passable(free, RASTER, doors) == [True]
    thick = free.copy()
    thick[:24, 34:46] = False                     # the wall's band grows 0.2 m into each room and 0.2 m into
    thick[31:, 34:46] = False                     # the opening from both jambs: 0.35 m of it is left
    assert doors_passable(thick, RASTER, doors) == [False]


def test_narrowest_gap_that_passes() -> None:
    # the eroded cells need every cell within 0.2 m free: at 0.05 m cells 9 cells (0.45 m) pass, 8 do not
    nine, doors9 = _wall_with_doors((1.0, 1.45))
    eight, doors8 = _wall_with_doors((1.0, 1.40))
    assert doors_passable(nine, RASTER, doors9) == [True]
    assert doors_passable(eight, RASTER, doors8) == [False]


def test_a_path_around_the_door_does_not_count() -> None:
    free, doors = _wall_with_doors((0.5, 1.3), (1.8, 2.6))
    shut = free.copy()
    shut[10:26, 38:42] = False                    # the first door shut; the second still joins the rooms
    assert doors_passable(shut, RASTER, doors) == [False, True]


def test_doors_in_any_direction() -> None:
    free = np.ones(RASTER.shape, dtype=bool)
    free[28:32, :] = False                        # a horizontal wall y in [1.4, 1.6)
    free[28:32, 20:36] = True                     # opening x in [1.0, 1.8)
    door = Door((1.4, 1.5), (0.0, -1.0), 0.8, 0.2)
    assert doors_passable(free, RASTER, [door]) == [True]
    safe = erode_disc(free, 0.2 / RES)
    moved = Door((3.0, 1.5), (0.0, 1.0), 0.8, 0.2)                # where the wall is solid
    assert not door_passable(safe, RASTER, moved)
    off = Door((10.0, 10.0), (1.0, 0.0), 0.8, 0.2)                # off the raster
    assert not door_passable(safe, RASTER, off)
    assert doors_passable(free, RASTER, []) == []


def test_definitions_name_the_thresholds() -> None:
    text = " ".join(map_metrics.definitions(0.6, 0.2).values())
    assert "p >= 0.6" in text and "p <= 0.2" in text and "0.2 m disc" in text and "unknown" in text
