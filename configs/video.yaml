# A real clip: the bare forearm of handpose3d (MIT), from the shared sample data.
# Run from the repository root: flow run configs/video.yaml
name: handpose3d-cam1
store: .flow
chunk: 8

decode:
  impl: file
  path: ../shared/data/videos/handpose3d_cam1_test.mp4
  start: 0
  end: 120
  stride: 1
  max_side: 640

splat:
  impl: mesh
  path: ../shared/data/meshes/sketchfab_rowley_bracelet_cuff.glb
  n: 20000
  scale: 0.035        # the model is ~2 units across; this makes it a 7 cm cuff

encode:
  output: out/handpose3d_cam1.mp4
  contact_sheet: out/handpose3d_cam1_contact.png
