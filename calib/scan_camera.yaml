%YAML:1.0
---
image_width: 1024
image_height: 768
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1831.7, 0., 515.20000000000005, 0., 1829.3,
       381.60000000000002, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -0.16200000000000001, 0.20999999999999999,
       0.00059999999999999995, -0.00040000000000000002,
       -0.089999999999999997 ]
# floor pose: p_camera = R p_world + t (world frame of SPEC.md, mm)
rotation_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.99972586486562187, -0.010469487480941248,
       0.020942419883356957, -0.010799423436116819, -0.99981836392612433,
       0.015703872437568347, 0.02077420448854447, -0.01592573351448474,
       -0.99965734301304154 ]
translation_vector: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -607.26085996217228, -240.86147722229077, 2334.2998943469752 ]
