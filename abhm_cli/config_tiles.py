"""Settings of tiled builds and of the keyframe filter (issue 11), a section each of ``Settings``.

Kept apart from config.py so that the tiling work touches config.py only through its hooks: the two
sections, their ranges (``TILE_RULES``, checked by ``config.RULES`` like every other setting) and the
one check that relates them to the model (``check_tiles``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from abhm_cli.errors import UsageError

AUTO = "auto"


@dataclass
class TileSettings:
    # None: one model over all data (the untiled build). A number of metres, or "auto" (from a
    # memory estimate, abhm_cli/tiles.py::auto_tile_size).
    size: str | None = None
    # Data margin (m) around each tile: a tile trains on the samples within this distance of its
    # square. None: twice the kernel radius. Must be at least the kernel radius (GUIDE §8).
    margin: float | None = None
    # Dask: tcp://HOST:PORT of a running scheduler; None starts an embedded LocalCluster.
    scheduler: str | None = None
    workers: int = 0                  # LocalCluster worker processes; 0: one per core
    connect_timeout: float = 10.0     # seconds to reach a scheduler before giving up

    @property
    def enabled(self) -> bool:
        return self.size not in (None, "", "none")

    def size_metres(self) -> float | None:
        """The fixed tile size, or None for ``auto``."""
        return None if self.size == AUTO else float(self.size)  # type: ignore[arg-type]


@dataclass
class KeyframeSettings:
    # A scan is kept when the laser moved at least min_travel metres or turned at least
    # min_rotation_deg degrees since the last kept scan (0 and 0: every scan is kept).
    min_travel: float = 0.0
    min_rotation_deg: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.min_travel > 0 or self.min_rotation_deg > 0


# The ranges of these settings, as keyword arguments of ``config.Rule`` (config.py builds the rules).
# Lengths stop at 100 km, the farthest a sample lies from the origin (config.MAX_LENGTH): a tile of
# 200 km holds all of any map; a timeout of a day is longer than any start-up.
TILE_RULES: dict[str, dict[str, Any]] = {
    "tiles.size": {"low": 0, "open_low": True, "high": 2e5, "optional": True, "words": (AUTO,)},
    "tiles.margin": {"low": 0, "open_low": True, "high": 1e5, "optional": True},
    "tiles.scheduler": {"optional": True, "pattern": r"(tcp|tls|inproc|ucx|ws|wss)://\S+",
                        "text": "a scheduler address like tcp://HOST:PORT"},
    "tiles.workers": {"low": 0, "high": 4096, "text": "an integer in [0, 4096] (0: one per core)"},
    "tiles.connect_timeout": {"low": 0, "open_low": True, "high": 86400},
    "keyframes.min_travel": {"low": 0, "high": 1e5},
    "keyframes.min_rotation_deg": {"low": 0, "high": 180},
}


def default_margin(radius: float) -> float:
    """Twice the kernel radius: at the middle of a blend (h = radius from the edge) a tile's kernels
    still see all the data within their radius."""
    return 2.0 * radius


def check_tiles(tiles: TileSettings, radius: float, source: str | None, label: Callable[[str], str]) -> None:
    """What the ranges cannot say: the margin reaches the kernel radius, and a tile is no smaller
    than its margin (or the blending ramps of its two edges would overlap)."""
    margin = tiles.margin if tiles.margin is not None else default_margin(radius)
    if tiles.margin is not None and margin < radius:
        raise UsageError(source, f"{label('tiles.margin')} {margin:g} m is less than the kernel radius {radius:.3g} m "
                                 "(model.cutoff x lengthscale): a tile's kernels would miss data")
    if tiles.enabled and tiles.size != AUTO and float(tiles.size) < margin:  # type: ignore[arg-type]
        raise UsageError(source, f"{label('tiles.size')} {float(tiles.size):g} m is smaller than the tile margin "  # type: ignore[arg-type]
                                 f"{margin:g} m; use larger tiles or a smaller --tile-margin")
