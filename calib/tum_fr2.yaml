# TUM RGB-D Freiburg 2 (Kinect): calibrated colour camera, depth registered to colour. Source: https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats
camera_name: "tum_fr2"
image_width: 640
image_height: 480
camera_matrix:
  rows: 3
  cols: 3
  data: [520.9, 0.0, 325.1, 0.0, 521.0, 249.7, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.2312, -0.7849, -0.0033, -0.0001, 0.9172]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [520.9, 0.0, 325.1, 0.0, 0.0, 521.0, 249.7, 0.0, 0.0, 0.0, 1.0, 0.0]
depth_scale: 5000.0
