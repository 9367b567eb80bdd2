# Every abhm setting with its default. Copy, edit, and pass with --config FILE.yaml.
# Precedence: defaults < this file < ABHM_* environment < command-line flags.
# null means 'derived from the hinge spacing' (see the README's priors table).
# Every value is checked (finite, in its range: RULES in abhm_cli/config.py) before any input is read.
input:
  flaser_angles: auto
  flaser_fov_deg: 180.0
  # Time window (--start / --end): an absolute stamp in seconds, or '+S' (quoted: YAML reads +12.5
  # unquoted as the number 12.5, an absolute stamp) for S seconds after the first scan.
  start: null
  end: null
  poses: null        # a TUM trajectory (--poses traj.tum) giving the scan poses (formats/tum.md)
  poses_frame: null  # ROS: the frame it gives the poses of (default: the scan frame)
ros:
  scan_topic: []     # one topic, or a list to merge several: [/front/scan, /rear/scan]
  pose_source: auto  # auto, tf, odom or pose
  pose_topic: null
  fixed_frame: null
  typestore: ros2_humble
  deskew: false
  cloud_z_min: -0.1
  cloud_z_max: 0.1
  cloud_frame: null
samples:
  max_range: 40.0
  free_per_metre: 0.5
  hit_margin: 0.05
  no_return_free_cap: 10.0
  min_free_per_beam: 1
model:
  hinge_spacing: 0.35
  placement: data
  surface_spacing: 0.1
  surface_min_scans: 1
  learn_positions: true
  learn_lengthscales: true
  aggregation_lengthscales: []
  cutoff: 3.0
  bounds_margin: 1.0
  priors:
    weight_mean: 0.0
    weight_var: 100.0
    lengthscale: null
    gamma_shape: 2.0
    position_var: null
train:
  iterations: null
  batch_size: 4096
  learning_rate: 0.05
  checkpoint_every: 500
  warmup_fraction: 0.2
  seed: 0
  threads: 0
holdout:
  spec: none
tiles:                 # tiled builds (README "Large maps")
  size: null           # metres, or auto; null: one model over all data
  margin: null         # metres of data around each tile; null: twice the kernel radius
  scheduler: null      # tcp://HOST:PORT of a running Dask scheduler; null: an embedded LocalCluster
  workers: 0           # LocalCluster worker processes; 0: one per core
  connect_timeout: 10.0
keyframes:             # keep a scan when the laser moved min_travel m or turned min_rotation_deg
  min_travel: 0.0
  min_rotation_deg: 0.0
