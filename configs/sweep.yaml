# A small grid over the demo: 2 scene seeds x 2 bracelets. The scene of each seed is rendered
# once and shared by both bracelets. Run: flow sweep configs/sweep.yaml
base: demo.yaml
set:
  scene.frames: 24
  encode.output: out/sweep/{point}/demo.mp4
  encode.contact_sheet: out/sweep/{point}/contact.png
grid:
  scene.seed: [0, 1]
  splat.kind: [gold_bangle, stone_bangle]
