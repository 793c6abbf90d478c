---
image_width: 1280
image_height: 1024
camera_name: Basler_22149788
camera_matrix:
  rows: 3
  cols: 3
  data:
    - 718.1845959822692
    - 0.0
    - 629.3350643941213
    - 0.0
    - 717.1478971897136
    - 529.1427024335308
    - 0.0
    - 0.0
    - 1.0
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data:
    - -0.24195926379253735
    - 0.07271769284085167
    - 0.0016072162528648504
    - 0.011052640316706303
    - 0.0
rectification_matrix:
  rows: 3
  cols: 3
  data:
    - 1.0
    - 0.0
    - 0.0
    - 0.0
    - 1.0
    - 0.0
    - 0.0
    - 0.0
    - 1.0
projection_matrix:
  rows: 3
  cols: 4
  data:
    - 718.1845959822692
    - 0.0
    - 629.3350643941213
    - 0.0
    - 0.0
    - 717.1478971897136
    - 529.1427024335308
    - 0.0
    - 0.0
    - 0.0
    - 1.0
    - 0.0
