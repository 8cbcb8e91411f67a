# A real clip given only by its path: camera from the default field of view, the bracelet
# placed automatically (place: auto). Run from the repository root:
#   flow run configs/clips/cotracker_teddy.yaml
name: cotracker_teddy
store: .flow
chunk: 8

decode:
  impl: file
  path: ../shared/data/videos/cotracker_teddy.mp4

landmarks:
  seed: [150, 322]     # which arm: a click near the annotated wrist (both arms are in view)
  seed_frame: 50

metrics:
  annotations: tests/data/annotations/cotracker_teddy.json
