# A real clip given only by its path: camera from the default field of view, the bracelet
# placed automatically (place: auto). Run from the repository root:
#   flow run configs/clips/cotracker_pillow.yaml
name: cotracker_pillow
store: .flow
chunk: 8

decode:
  impl: file
  path: ../shared/data/videos/cotracker_pillow.mp4

landmarks:
  seed: [310, 198]     # which arm: a click near the annotated wrist (both arms are in view)
  seed_frame: 0

metrics:
  annotations: tests/data/annotations/cotracker_pillow.json
