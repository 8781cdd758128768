# TUM RGB-D Freiburg 3 (Asus Xtion): images already undistorted, depth registered to colour. Source: https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats
camera_name: "tum_fr3"
image_width: 640
image_height: 480
camera_matrix:
  rows: 3
  cols: 3
  data: [535.4, 0.0, 320.1, 0.0, 539.2, 247.6, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [535.4, 0.0, 320.1, 0.0, 0.0, 539.2, 247.6, 0.0, 0.0, 0.0, 1.0, 0.0]
depth_scale: 5000.0
