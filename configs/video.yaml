# A real clip: the bare forearm of handpose3d (MIT), from the shared sample data, with the
# camera's own calibration and a placement on frame 0 (what `flow gui` will write).
# Run from the repository root: flow run configs/video.yaml
name: handpose3d-cam1
store: .flow
chunk: 8

decode:
  impl: file
  path: ../shared/data/videos/handpose3d_cam1_test.mp4
  start: 230         # the calmer second half: the hand hovers and turns over the desk
  end: 290           # past ~frame 275 the forearm turns its anchors out of view: tracking is
                     # lost and those frames are flagged (pose.flag), see the issue notes
  stride: 1
  max_side: 640       # 720x720 -> 640x640; the calibration is rescaled to it

camera:
  impl: opencv-dat
  path: ../shared/data/calibration/c1.dat   # K and 5 distortion coefficients at 720x720

splat:
  impl: mesh
  path: ../shared/data/meshes/sketchfab_rowley_bracelet_cuff.glb
  n: 20000
  scale: 0.035        # the model is ~2 units across; this makes it a 7 cm cuff

place:
  impl: manual
  frame: 0
  center: [282, 290]  # px on the 640x640 frame: on the forearm just before the wrist
  elbow: [182, 312]   # a point along the forearm toward the elbow
  hand: [382, 268]    # ... and toward the hand
  width_px: 52        # the wrist's apparent width: sets the depth from the cuff's inner radius
  roll_deg: 0
  band_elbow: 0.10    # m of forearm to anchor on
  min_distance: 5
  quality: 0.003

depth:
  impl: proxy

metrics:

encode:
  input: blend
  sides: [camera, preview]
