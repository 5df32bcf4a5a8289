# The camera position the paper states (Sec. IV) instead of the released code's (0, 0.27, 0.55).
extends: paper
name: paper-camera
scene:
  camera:
    eye_m: [0.003, 0.23, 0.53]
