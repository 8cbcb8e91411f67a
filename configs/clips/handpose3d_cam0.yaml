# A real clip with nothing but the video and its camera's calibration: the bracelet is placed
# automatically (place: auto) from the landmark stage. Run from the repository root:
#   flow run configs/clips/handpose3d_cam0.yaml
name: handpose3d_cam0
store: .flow
chunk: 8

decode:
  impl: file
  path: ../shared/data/videos/handpose3d_cam0_test.mp4
  max_side: 640      # 720x720 -> 640x640; the calibration is rescaled to it

camera:
  impl: opencv-dat
  path: ../shared/data/calibration/c0.dat

metrics:
  annotations: tests/data/annotations/handpose3d_cam0_test.json
