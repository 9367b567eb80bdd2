# abhm settings, each with its default. Copy, edit, pass with --config FILE.yaml.
# Precedence: defaults < --config FILE.yaml < ABHM_<SECTION>_<KEY> environment < command-line flags.
# Every value is checked (finite, in its range) before any input is read; unknown keys are refused.
input:
  # CARMEN FLASER beam angles (the lines carry none): ramos-ott puts beam i of n at theta - fov/2 + i
  #   fov/n (the Intel convention), inclusive spreads them over [-fov/2, +fov/2], auto takes ramos-ott
  #   for even beam counts and inclusive for odd (one of auto, ramos-ott, inclusive)
  flaser_angles: auto
  # CARMEN FLASER field of view (degrees) (> 0 and <= 360)
  flaser_fov_deg: 180.0
  # Skip scans before this time: an absolute stamp in seconds (the log's clock), or +S for S seconds
  #   after the first scan.
  start: null
  # Skip scans after this time: an absolute stamp in seconds, or +S after the first scan.
  end: null
  # A TUM trajectory (timestamp tx ty tz qx qy qz qw, as evo writes it) that gives the scans their
  #   poses, in place of the log's tf / odometry.
  poses: null
  # ROS: the frame whose poses --poses holds (default: the scan frame); the log's static tf places the
  #   laser below it.
  poses_frame: null
  # the frame the poses of CARMEN and CSV logs are in (they name none; ROS logs record their fixed
  #   frame); stored in the model and the rasters, a warning when it is not map
  frame_id: map
ros:
  # ROS: the LaserScan / PointCloud2 topic (required when there are several); repeat it, or give a comma
  #   list, to merge several (front and rear lidars).
  scan_topic: []
  # ROS: where poses come from.
  pose_source: auto
  # ROS: the odometry or pose topic, when several exist.
  pose_topic: null
  # ROS: the map frame (default: root of the tf tree above the scan frame; with --poses, the
  #   trajectory's frame, called map unless named here).
  fixed_frame: null
  # ROS: message definitions for bags that store none (default ros2_humble).
  typestore: ros2_humble
  # ROS: per-beam poses from time_increment.
  deskew: false
  # PointCloud2: lowest height kept in the 2D slice (m). (>= -100000 and <= 100000)
  cloud_z_min: -0.1
  # PointCloud2: highest height kept (m). (>= -100000 and <= 100000)
  cloud_z_max: 0.1
  # PointCloud2: frame the height band is applied in.
  cloud_frame: null
samples:
  # beams at or beyond this (m) are no-returns: free points only, no endpoint (> 0 and <= 200 m, the
  #   longest beam abhm follows)
  max_range: 40.0
  # free training samples per metre of beam, drawn uniformly (>= 0 and <= 1000)
  free_per_metre: 0.5
  # free samples stop this far (m) before the hit (>= 0 and <= 100000)
  hit_margin: 0.0
  # a no-return beam gives free samples (and observes cells) up to this distance (m) (>= 0 and <= 200 m)
  no_return_free_cap: 10.0
  # free samples per beam at least (>= 0 and <= 1e+06)
  min_free_per_beam: 1
model:
  # metres between hinges at initialisation (lengths: at least a millimetre, which float32 coordinates
  #   still resolve, and at most 100 km, the farthest a sample may lie from the origin) (>= 0.001 and <=
  #   100000)
  hinge_spacing: 0.35
  # initial hinge placement: data puts hinges only where the samples are (open-space cells the beams
  #   reached, surface hinges at the hits); the others fill the bounding box (one of data, grid, mc,
  #   halton, ghalton, sobol)
  placement: data
  # data placement: one surface hinge per cell of this size (m) holding hits (0: none) (0 or >= 0.001
  #   and <= 100000)
  surface_spacing: 0.1
  # data placement: ... of at least this many scans (an integer in [1, 2**63 - 1])
  surface_min_scans: 1
  # learn the hinge positions (false: the stationary variant)
  learn_positions: true
  # learn the lengthscales (false: fixed at the prior mode)
  learn_lengthscales: true
  # kernel aggregation: fixed lengthscales (m) on every hinge; empty: one learned kernel per hinge
  #   (ABHM); each kernel multiplies the work of a step (at most 32 values, each >= 0.001 and <= 100000)
  aggregation_lengthscales: []
  # kernels are truncated beyond cutoff x the largest lengthscale on either axis (> 0 and <= 10)
  cutoff: 3.0
  # metres added around the samples' extent when placing hinges (>= 0 and <= 100000)
  bounds_margin: 1.0
  priors:
    # prior mean of every weight (a logit beyond +-17 is already 0 or 1 in float32) (>= -1000 and <=
    #   1000)
    weight_mean: 0.0
    # prior variance of every weight (a std of 1e-3 to 10^6, the weight at which training stops as
    #   diverged) (>= 1e-06 and <= 1e+12)
    weight_var: 100.0
    # prior mode of the lengthscale (m; null: 0.7 x the hinge spacing) (>= 0.001 and <= 100000)
    lengthscale: null
    # shape alpha of the Gamma prior on gamma = 1/(2 l^2) (its rate stays a normal float32; 10^6 pins
    #   the lengthscale to 0.1 %) (>= 0.001 and <= 1e+06)
    gamma_shape: 2.0
    # variance of the hinge position prior (m^2; null: the hinge spacing squared) (>= 1e-06 and <=
    #   1e+10)
    position_var: null
train:
  # SVI steps (null: at least 1000 and 10 passes over the training samples; at most 10^8, the loss
  #   history a model file holds) (>= 0 and <= 1e+08)
  iterations: null
  # training points per step (an integer in [1, 2**63 - 1])
  batch_size: 4096
  # Adam's learning rate at the start (it decays to a tenth over the run); about what a step moves a
  #   weight, a log lengthscale or a position (in hinge spacings) by (>= 1e-12 and <= 1)
  learning_rate: 0.05
  # steps between checkpoints (an integer in [1, 2**63 - 1])
  checkpoint_every: 500
  # share of the steps that fit the weights only, before positions and lengthscales learn (>= 0 and <=
  #   1)
  warmup_fraction: 0.5
  # seed of samples, split, hinge placement and training (an integer in [0, 2**63 - 1])
  seed: 0
  # torch CPU threads (0: one, with a second core preparing the next batch; more than the CPUs this
  #   process may use run as many as it may) (an integer in [0, 1024] (0: torch's default))
  threads: 0
holdout:
  # none, or blocks:PCT:LEN: hold out PCT of the scans as random blocks of LEN consecutive scans
  spec: none
observation:
  # build: cell side (m) of the record of the cells the training beams observed, stored in the model and
  #   read at any output resolution (2^30 cells of at least a millimetre reach the 100 km samples may
  #   lie from the origin) (>= 0.001 and <= 10)
  resolution: 0.05
map:
  # predict / evaluate: p >= this reads occupied (a trinary YAML always says nav2's 0.65) (> 0 and < 1)
  occupied_thresh: 0.95
  # predict / evaluate: p <= this reads free where known (a trinary YAML always says 0.196) (> 0 and <
  #   1)
  free_thresh: 0.25
  # predict / evaluate: a cell is known when at least this share of its area was observed (0: no
  #   observation test); unknown cells are never free (>= 0 and <= 1)
  min_observed_fraction: 0.5
  # predict / evaluate: a cell whose predictive variance exceeds this is unknown (null: no variance
  #   test) (> 0 and <= 0.25 (the largest variance of a probability), or null)
  max_variance: 0.05
tiles:
  # build: square tiles of this many metres, each its own ABHM on a Dask cluster, or auto (from a memory
  #   estimate); null: one model over all the data (a number > 0 and <= 200000 or 'auto')
  size: null
  # build: metres of data around each tile (null: twice the kernel radius; at least the radius) (> 0 and
  #   <= 100000)
  margin: null
  # build: tcp://HOST:PORT of a running Dask scheduler (null: an embedded LocalCluster) (a scheduler
  #   address like tcp://HOST:PORT)
  scheduler: null
  # build: worker processes of the embedded cluster (0: one per core) (an integer in [0, 4096] (0: one
  #   per core))
  workers: 0
  # build: seconds to reach the scheduler (and a worker) before giving up (> 0 and <= 86400)
  connect_timeout: 10.0
keyframes:
  # keep a scan only when the laser moved this many metres since the last kept one (or turned) (>= 0 and
  #   <= 100000)
  min_travel: 0.0
  # ... or turned this many degrees (0 and 0: every scan is kept) (>= 0 and <= 180)
  min_rotation_deg: 0.0
