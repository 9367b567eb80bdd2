"""Write formats/samples/ground_truth_tiny.npz, the golden ground-truth raster (schema 2).

Run from the repository root: ``.venv/bin/python formats/samples/make_ground_truth_tiny.py``.
The raster is drawn by hand so that the axes convention is visible: 6 rows x 8 columns of
0.25 m cells, lower-left corner at world (-1.0, 2.0).

    row 5 (highest y)   . . . . . . . .      # occupied   o observed and free
    row 4               # . . . . . . .      . not observed   D a door (free, observed)
    row 3               # o o o o # o .
    row 2               D o o o o o o .
    row 1               # o o o o o o .
    row 0 (lowest y)    # # # # # # # #      (row 0 is observed too)

so the wall along the lowest y is row 0, the wall along the lowest x is column 0 with a door one
cell wide at row 2 (centre (-0.875, 2.625), across +x, width and depth 0.25 m), and the lone
obstacle cell is (row 3, col 5), covering x in [0.25, 0.5), y in [2.75, 3.0).

``ground_truth_tiny_schema1.npz`` is the same raster as an older abhm wrote it (schema 1: no doors,
the door cell (row 2, col 0) still occupied); it stays to show that such files load.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from abhm_cli.formats.ground_truth import Door, GroundTruth, save_ground_truth  # noqa: E402

RESOLUTION = 0.25
ORIGIN = (-1.0, 2.0)


def tiny_truth() -> GroundTruth:
    occupied = np.zeros((6, 8), dtype=bool)
    occupied[0, :] = True          # wall along the lowest y
    occupied[:5, 0] = True         # wall along the lowest x
    occupied[3, 5] = True          # a lone obstacle cell
    occupied[2, 0] = False         # the door
    observed = np.zeros_like(occupied)
    observed[0, :] = True
    observed[:5, 0] = True
    observed[1:4, 1:7] = True
    door = Door(centre=(-0.875, 2.625), across=(1.0, 0.0), width=0.25, depth=0.25)
    return GroundTruth(occupied, observed, RESOLUTION, ORIGIN, world="hand-made", seed=None, doors=[door])


def main() -> None:
    save_ground_truth(HERE / "ground_truth_tiny.npz", tiny_truth())


if __name__ == "__main__":
    main()
