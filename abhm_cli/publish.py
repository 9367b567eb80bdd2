"""What a published map says about each cell: occupied, free or unknown.

The model gives every point a probability p and a predictive variance; the observation record
(``abhm_cli/observation.py``) gives the share of each cell that the training beams observed. A cell is
*known* when that share is at least ``min_observed_fraction`` and, when ``max_variance`` is set, its
variance is at most ``max_variance``. The published occupancy is p where the cell is known and NaN,
unknown, everywhere else: a cell no beam observed is neither free nor occupied, as a grid has it.
(What the model says behind a wall's observed face, inside the wall, is a guess; the face itself is
observed, holds the hits, and stays occupied, so unknown behind it opens no path.) The published map
then reads occupied where p >= ``occupied_thresh``, free where p <= ``free_thresh``, unknown otherwise.

Why ``occupied_thresh`` is 0.95 by default, not the 0.65 a grid uses (a trinary YAML still says 0.65,
as nav2 writes it): the map's p near a surface weighs hits against free samples drawn at
``samples.free_per_metre`` (0.5 a metre), where a grid weighs them against every cell a beam crossed;
at 0.05 m cells a grid's 0.65 corresponds to p of about 0.99, and the band 0.65-0.95 is mostly the
free side of walls. Measured, default build of every Intel scan, known cells, walls against a
counting grid of the same scans: precision / recall 0.69 / 0.997 at 0.65, 0.83 / 0.987 at 0.9,
0.89 / 0.966 at 0.95 (benchmarks/results/walls_default.md); held out (split seed 0) 0.889 / 0.956 at
0.95; simulated rooms, corridors and clutter worlds, recall at least 0.988 at 0.95. A wall's p reaches
0.95 because the predictive variance is corrected for overlapping kernels (model/abhm.py); with the
mean-field variance, held-out recall at 0.95 was 0.85-0.94 (split seeds 0-2).

A model without an observation record (schema 1, written before it existed) counts the cells inside
its hinges' bounds as observed (``observation.BoundsCoverage``), so the variance test does the work
there: the caller warns.

Every map output (``predict``'s images, nav2 map, ``.npy`` rasters and point queries, the Python
API, ``evaluate``'s map metrics) goes through ``MapRule.publish``, so they agree cell for cell.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from abhm_cli.config import MapSettings
from abhm_cli.observation import Coverage, ObservationRecord

__all__ = ["MapRule", "NO_RECORD_WARNING", "frame_warning"]

NO_RECORD_WARNING = ("{path}: the model has no observation record (written by abhm before 0.2, model schema 1): "
                     "{what}; rebuild it to mark the cells no beam observed as unknown")


def frame_warning(frame: str) -> str:
    """What a user publishing a map in ``frame`` (not ``map``) must be told."""
    return (f"the map is in frame {frame!r}, not 'map': nav2's map_server publishes a map in its frame_id "
            f"parameter (default map), so set frame_id: {frame} there or localise the robot in this frame")


@dataclass(frozen=True)
class MapRule:
    # the defaults are MapSettings' (config.py), the one home of every default
    occupied_thresh: float = MapSettings.occupied_thresh
    free_thresh: float = MapSettings.free_thresh
    min_observed_fraction: float = MapSettings.min_observed_fraction
    max_variance: float | None = MapSettings.max_variance

    @classmethod
    def from_settings(cls, settings: MapSettings) -> "MapRule":
        return cls(**asdict(settings))

    def known(self, observed: np.ndarray | None, variance: np.ndarray | None) -> np.ndarray | None:
        """Cells that pass the tests (None: no test applies, every cell is known). ``observed``: the
        observed share of each cell (None: no observation test); ``variance``: the predictive variance."""
        known: np.ndarray | None = None
        if observed is not None and self.min_observed_fraction > 0:
            known = np.asarray(observed) >= self.min_observed_fraction
        if variance is not None and self.max_variance is not None:
            with np.errstate(invalid="ignore"):
                low = np.asarray(variance) <= self.max_variance
            known = low if known is None else known & low
        return known

    def publish(self, p: np.ndarray, variance: np.ndarray | None = None,
                observed: np.ndarray | None = None) -> np.ndarray:
        """The published occupancy: p (its float type kept, at least float32), NaN where unknown (see the
        module docstring)."""
        p = np.asarray(p)
        out = p.astype(np.result_type(p.dtype, np.float32), copy=True)
        known = self.known(observed, variance)
        if known is not None:
            out[~known] = np.nan
        return out

    def classes(self, published: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(free, occupied) masks of a published raster; NaN is neither."""
        with np.errstate(invalid="ignore"):
            occupied = published >= self.occupied_thresh
            free = published <= self.free_thresh
        return free, occupied

    def counts(self, published: np.ndarray) -> dict[str, int]:
        free, occupied = self.classes(published)
        n_free, n_occupied = int(np.count_nonzero(free)), int(np.count_nonzero(occupied))
        return {"free": n_free, "occupied": n_occupied, "unknown": int(published.size) - n_free - n_occupied}

    def describe(self, coverage: Coverage | None) -> dict[str, Any]:
        """The rule as written into ``_raster.json`` and evaluation reports."""
        tests = []
        if coverage is not None and self.min_observed_fraction > 0:
            where = ("observed by a training beam" if isinstance(coverage, ObservationRecord)
                     else "inside the hinges' bounds (the model has no observation record)")
            tests.append(f"at least {self.min_observed_fraction:g} of the cell {where}")
        if self.max_variance is not None:
            tests.append(f"predictive variance at most {self.max_variance:g}")
        return {**asdict(self),
                "known": " and ".join(tests) if tests else "every cell (no test applies)",
                "rule": f"occupied p >= {self.occupied_thresh:g}; free p <= {self.free_thresh:g} and known; "
                        f"otherwise unknown (never free)"}
