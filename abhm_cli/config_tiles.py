"""Settings of tiled builds and of the keyframe filter (issue 11), a section each of ``Settings``.

Kept apart from config.py so that the tiling work touches config.py only through a two-line hook.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

AUTO = "auto"
_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://\S+$")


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


def validate(tiles: TileSettings, keyframes: KeyframeSettings, bad: Callable[[str], None]) -> None:
    if tiles.enabled and tiles.size != AUTO:
        try:
            size = float(tiles.size)  # type: ignore[arg-type]
        except ValueError:
            size = -1.0
        if not size > 0:
            bad(f"tiles.size must be a positive number of metres or 'auto', not {tiles.size!r}")
    if tiles.margin is not None and not tiles.margin > 0:
        bad("tiles.margin must be positive")
    if tiles.workers < 0:
        bad("tiles.workers must be >= 0 (0: one per core)")
    if not tiles.connect_timeout > 0:
        bad("tiles.connect_timeout must be positive")
    if tiles.scheduler is not None and not _ADDRESS.match(tiles.scheduler):
        bad(f"tiles.scheduler must be an address like tcp://HOST:PORT, not {tiles.scheduler!r}")
    if keyframes.min_travel < 0 or keyframes.min_rotation_deg < 0:
        bad("keyframes.min_travel and min_rotation_deg must not be negative")
