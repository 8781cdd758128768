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
tracking:
  start: mix              # zero | const_vel | mix
  levels: [[10240, 32], [3072, 16], [1024, 8]]
  iterations: 20
  s0: 0.09
  max_advantage: 200
  early_stop: true
  early_stop_trans: 0.0005
  early_stop_rot_deg: 0.05
  min_valid_depth: 0.5
  particle_seed: 2026
data:
  stride: 1
  drop: 0.0
  seed: 0
  max_frames: null
  depth_scale: null
  intrinsics: null
