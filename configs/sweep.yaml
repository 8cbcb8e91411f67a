# A small grid over the demo: 2 scene seeds x 2 bracelets. The scene of each seed is rendered
# once and shared by both bracelets. Run: flow sweep configs/sweep.yaml
# Each point's outputs go to out/sweep/<point>/ (video.mp4, contact.png, metrics.json, ...).
base: demo.yaml
set:
  scene.frames: 24
grid:
  scene.seed: [0, 1]
  splat.kind: [gold_bangle, stone_bangle]
