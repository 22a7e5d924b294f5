image_width: 640
image_height: 480
camera_name: tracking_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [817.6375061412854, 0.0, 323.5938583559971, 0.0, 816.3651412398974, 236.78434229710794,
    0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.09827315986674981, 0.6542808473705712, -0.0021200022999348592, -0.0008686786791639071,
    0.04884436157554479]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [817.6375061412854, 0.0, 323.5938583559971, 0.0, 0.0, 816.3651412398974, 236.78434229710794,
    0.0, 0.0, 0.0, 1.0, 0.0]
