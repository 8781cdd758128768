# profusion_live defaults. Null = chosen from the dataset scale at run time; the resolved values
# are written to config.yaml beside every output. Override with `--config FILE` and CLI flags.
volume:
  voxel_size: null        # metres; 1 cm for TUM/ETH3D-like data, 2 cm for rooms
  trunc: null             # metres; 4 voxels, at least 3 cm
  dims: null              # voxels [x, y, z], multiples of 8
  first_cam: [0.5, 0.5, 0.25]   # first camera position as fractions of the grid extent
  depth_min: 0.1
  depth_max: 8.0
  max_weight: 40
  mark_stride: 2
  carve_free_space: false # also update the voxels between camera and surface (free-space carving)
  device: auto            # auto (GPU when usable) | cpu | cuda | cuda:N
  weighting: none         # none | depth (1/z^2) | depth_angle (1/z^2 x cos of the viewing angle)
tracking:
  method: ours            # ours | reference (the paper's tracker exactly, tracking/reference.py)
  start: mix              # zero | const_vel | features | imu | mix (all available)
  levels: [[10240, 32], [3072, 16], [1024, 8]]
  iterations: 20
  s0: 0.09
  max_advantage: 200
  early_stop: true
  early_stop_trans: 0.003
  early_stop_rot_deg: 0.3
  min_valid_depth: 0.5
  particle_seed: 2026
  features: orb           # orb | sift
  feature_policy: on_demand   # on_demand | always (features in mix only when cheap starts fail)
  feature_trigger_m: 0.03     # on_demand also when RO corrected the start by more than 3 cm ...
  feature_trigger_deg: 3.0    # ... or 3 degrees (fast motion, dropped frames)
  feature_count: 1000
  feature_scale: 1.0
  feature_ratio: 0.8
  feature_inlier_m: 0.03
  feature_min_inliers: 15
  feature_ransac_iters: 200
  good_overlap: 0.5       # GOOD: share of points in observed voxels
  good_inlier: 0.75       # GOOD: share of observed points near the surface
  max_disagreement_m: 0.05
  max_disagreement_deg: 5.0
  lost_after: 3           # consecutive non-GOOD frames -> LOST (relocalise)
  keyframe_every: 5
  keyframe_trans: 0.10
  keyframe_rot_deg: 10.0
  keyframe_max: 200
  keyframe_background: true      # keyframe features extracted in a worker thread (same results)
  reloc_candidates: 3
  reloc_confirm: 3
  regressor_weights: null # path of profusion_pr.pth; null = weight-free starts only
  regressor_arch: vitl    # vitl | vitb | vits
  regressor_policy: auto  # auto | always
  regressor_ignore_keys: []  # key prefixes of the weights file to drop (extra heads)
  refine: true            # dense point-to-TSDF Gauss-Newton after RO (off in method: reference)
  refine_levels: [[16, 2], [8, 2], [4, 2]]   # (pixel stride, iterations), coarse to fine
  refine_huber: 0.01      # metres
  refine_max_trans: 0.03  # reject (keep RO's pose) beyond 3 cm ...
  refine_max_rot_deg: 3.0 # ... or 3 degrees, or when the robust cost rises
  refine_min_points: 200
  refine_degenerate: 0.001   # directions weaker than this x the strongest keep RO's estimate
data:
  stride: 1
  drop: 0.0
  seed: 0
  max_frames: null
  depth_scale: null
  intrinsics: null
  intrinsics_scale: null
