"""abhm: continuous occupancy maps from lidar logs with Automorphing Bayesian Hilbert Maps."""

import os
from typing import TYPE_CHECKING, Any

# torch's OpenMP threads (libgomp) spin for a long while when they wait for work; on cores busy with
# anything else that made training steps 5-10x slower. A short spin keeps the speed on an idle machine
# and most of it on a busy one (100 Intel steps beside another build: 68 s with the default spin,
# 10 s with this one; 300 steps idle: 13.7 s default, 13.1 s this, 17.8 s OMP_WAIT_POLICY=PASSIVE).
# libgomp reads it when torch loads, so it is set before any module here imports torch; values the
# user exported win.
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ.setdefault("GOMP_SPINCOUNT", "10000")

__version__ = "0.1.0"

# The Python API (abhm_cli/api.py), imported on first use: the command line imports this package,
# and torch takes a second to load.
__all__ = ["__version__", "load_model", "build", "Model", "Raster", "Settings", "MapRule"]
_LAZY = {"load_model": "abhm_cli.api", "build": "abhm_cli.api", "Model": "abhm_cli.api", "Raster": "abhm_cli.api",
         "Settings": "abhm_cli.config", "MapRule": "abhm_cli.publish"}

if TYPE_CHECKING:
    from abhm_cli.api import Model, Raster, build, load_model
    from abhm_cli.config import Settings
    from abhm_cli.publish import MapRule


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'abhm_cli' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
