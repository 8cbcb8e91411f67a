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

splat:
  impl: builtin
  kind: gold_bangle

encode:
  input: decode
  output: out/demo.mp4
  contact_sheet: out/demo_contact.png
