# Microsoft 7-Scenes (Kinect v1) depth camera as given by the dataset; depth in mm, 65535 = invalid. Colour is not exactly registered to depth in 7-Scenes.
camera_name: "7scenes"
image_width: 640
image_height: 480
camera_matrix:
  rows: 3
  cols: 3
  data: [585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0]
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
  data: [585.0, 0.0, 320.0, 0.0, 0.0, 585.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
depth_scale: 1000.0
