# The built-in demo: a procedurally rendered forearm video with exact ground truth.
# `flow run` with no config runs this file. Paths are relative to the working directory.
name: demo
store: .flow
chunk: 8

scene:
  frames: 96
  width: 640
  height: 480
  fps: 30.0
  seed: 0

decode:
  impl: scene

camera:
  impl: scene           # the scene's true K (a real video would use fov, file or opencv-dat)

splat:
  impl: builtin
  kind: gold_bangle

landmarks:
  impl: none            # MediaPipe sees no real arm in the synthetic scene

place:
  impl: scene           # the scene's true bracelet pose on frame 0 (a real video: impl manual)
  frame: 0
  band_hand: 0.02       # the demo's hand is rigid with the forearm: anchors on it help

depth:
  impl: proxy           # the forearm proxy; `impl: scene` gives the true depth

metrics:
  truth: true           # the demo knows its poses (add `oracle: true` for PSNR/SSIM vs the oracle)

encode:
  input: blend          # the final, temporally smoothed frames (srgb: enhanced, preview: plain)
  sides: [camera, preview]   # out/demo/side_by_side.mp4: input | preview | final
