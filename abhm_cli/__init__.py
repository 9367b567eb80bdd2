"""abhm: continuous occupancy maps from lidar logs with Automorphing Bayesian Hilbert Maps."""

import os

# torch's OpenMP threads (libgomp) spin for a long while when they wait for work; on cores busy with
# anything else that made training steps 5-10x slower. A short spin keeps the speed on an idle machine
# and most of it on a busy one (100 Intel steps beside another build: 68 s with the default spin,
# 10 s with this one; 300 steps idle: 13.7 s default, 13.1 s this, 17.8 s OMP_WAIT_POLICY=PASSIVE).
# libgomp reads it when torch loads, so it is set before any module here imports torch; values the
# user exported win.
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ.setdefault("GOMP_SPINCOUNT", "10000")

__version__ = "0.1.0"
