# NOMINAL values only: Orbbec Femto Bolt depth, NFOV unbinned 640x576 (Azure-Kinect-compatible optics; the real lens has strong radial distortion, not modelled here). Replace with the device's factory calibration (pyorbbecsdk camera params / k4a calibration) before any metric use.
camera_name: "orbbec_femto_bolt_640x576_nfov"
image_width: 640
image_height: 576
camera_matrix:
  rows: 3
  cols: 3
  data: [504.0, 0.0, 319.5, 0.0, 504.0, 287.5, 0.0, 0.0, 1.0]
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
  data: [504.0, 0.0, 319.5, 0.0, 0.0, 504.0, 287.5, 0.0, 0.0, 0.0, 1.0, 0.0]
depth_scale: 1000.0
nominal: true
