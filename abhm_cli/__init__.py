"""abhm: continuous occupancy maps from lidar logs with Automorphing Bayesian Hilbert Maps."""

__version__ = "0.1.0"
