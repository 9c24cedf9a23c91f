# databuild pipeline configuration. Every key is checked (typos fail with the key named).
paths:
  raw: data/raw          # raw root (contract 1); `databuild build --raw` overrides
  calib: data/calib      # calibration root
  out: data/out          # output root (contract 2)
modalities: modalities.yaml   # the union modality spec, relative to this file
robots_dir: robots

validation:              # hard checks: a failed one rejects the episode (report names value + threshold)
  max_nonfinite: 0               # NaN/inf values allowed per stream
  black_frame_max_mean: 4.0      # frame mean intensity (0-255) at or below this is black
  max_black_run: 3               # longest allowed run of consecutive black frames
  ft_saturation_max_fraction: 0.005   # FT samples at or beyond the calibrated range
  max_drop_fraction: 0.2         # 1 - actual/expected samples per stream
  max_nonmonotonic_fraction: 0.01     # backwards timestamp steps after de-duplication
  discrepancy_warn_ms: 20.0      # cross-modal discrepancy: warning (contract 1.1)
  discrepancy_reject_ms: 50.0    # cross-modal discrepancy: rejects (contract 1.1)
  max_gap_periods: 4.0           # longest gap per stream in nominal periods (contract 1.1)
  max_latency_ms: 100.0          # device->host latency limit, causality (contract 1.1); flags
  min_duration_s: 1.0            # shortest usable common timeline

alignment:
  control_hz: 10                 # 10 (default) or 20
  max_staleness_periods: 4.0     # an aligned sample older than this many native periods is invalid

kinematics:
  action_source: measured        # measured: FK of consecutive steps | commanded: FK of joint_positions_cmd
  gripper_polarity: open_is_1    # action[6]: open_is_1 (Octo / Open X-Embodiment) | closed_is_1

features:
  savgol_window: 11              # Savitzky-Golay window (control steps, odd)
  savgol_order: 3
  grasp_close_fraction: 0.95     # closed once the fingers covered 95% of open -> tightest width
  grasp_open_fraction: 0.9       # open again below 90% (hysteresis)
  grasp_min_travel_m: 0.005      # less finger travel is no grasp
  contact_on_n: 2.0              # |F| after zero-offset compensation
  contact_off_n: 1.5             # hysteresis
  contact_min_duration_s: 0.05   # shorter bursts are ringing
  contact_min_gap_s: 0.05        # shorter dips between two contacts (a load hand-over) are bridged
  idle_speed_mps: 0.01
  idle_angular_radps: 0.05

consistency:                     # failed checks flag the episode for review (review_queue.csv, reviews.jsonl)
  projection_max_median_frac: 0.015    # EE projection: median marker error, share of the image diagonal
                                       # (clean sim ~0.3%, reference rig 0.9%, 2-4 cm camera bumps >= 2%)
  projection_within_tol_frac: 0.02
  projection_min_visible_frames: 5
  marker_min_pixels: 6
  joint_offset_max_explained_frac: 0.0014  # image motion one joint's encoder offset explains, share of the
                                       # diagonal (bench: clean sim <= 0.11%, reference rig 0.10%, 0.05 rad offsets >= 0.18%)
  force_lag_max_s: 0.03                # force onset vs the fingers' contact (clean sim -3..-6 ms, reference -11..-1 ms)
  camera_delay_max_s: 0.05             # the camera's own delay: its motion behind the commanded motion, less the
                                       # arm's response (half a 10 Hz step; clean sim <= 30 ms, 80 ms clock error seen as 78-82)
  velocity_max_rel_error: 0.25         # J(q) qd vs the seen marker's motion (depth back-projected): median
  velocity_min_speed_mps: 0.05
  depth_max_error_m: 0.02              # depth vs FK: median distance
  depth_radius_px: 2
  depth_min_frames: 5
  expected_flag_rate: [0.05, 0.15]     # the report warns outside this band

export:
  dataset: databuild_demo
  version: 0.1.0
  gzip_level: 4                        # HDF5 gzip; RLDS depth tensors are the same deflated frames
  split_fractions: [0.8, 0.1, 0.1]     # stratified by task variant x modality availability
  grouping_keys: []                    # e.g. [scene, operator]: episodes sharing them share a split
  stats:                               # normalization statistics, train split only
    image_every: 10                    # RGB per-channel mean/std from every 10th frame
    depth_every: 10
    relative_accuracy: 0.005           # quantiles within 0.5% of the true value (DDSketch)
  png_compression: 3                   # zlib level of the RLDS export's PNG frames (lossless at any level)
  rlds_shards: episode                 # one RLDS shard per episode, linked to its cached record (tfds: TFDS's count, copied)
  hdf5_layouts: [contract]             # add robomimic and/or act for those loaders
  act_pad_to: null                     # ACT layout: pad to this many steps (null: the longest episode)
  targets: [rt2, octo, openvla, diffusion_policy]   # conf/targets/*.yaml checked by the verify stage
  verify_max_episodes: 100
  verify_side_by_side: false          # true: both loaders at once (~13% faster on 2 cores; peak ~0.14 GB higher)
  verify_frame_stride: 4               # frames decoded on every 4th step and the last; vectors on every step

runner:
  kind: processes                # Prefect's process pool (h5py serialises threads on one lock); threads; or dask
  address: null                  # dask: scheduler address (tcp://host:8786); null starts a LocalCluster of max_workers
  max_workers: 2                 # task runs at once; also the export's and RLDS writer's worker processes
  episodes_per_task: auto        # episodes per task run through every per-episode stage; auto: shrinking batches (large first, single episodes last)
  min_free_mb: 1024              # stop the build (nothing published) when the output filesystem has less free
  isolate: true                  # RLDS assembly and verify loaders in their own processes (TFDS/TF/torch leave with them)
