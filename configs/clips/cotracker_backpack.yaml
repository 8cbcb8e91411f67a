# A real clip given only by its path: camera from the default field of view, the bracelet
# placed automatically (place: auto). Run from the repository root:
#   flow run configs/clips/cotracker_backpack.yaml
name: cotracker_backpack
store: .flow
chunk: 8

decode:
  impl: file
  path: ../shared/data/videos/cotracker_backpack.mp4

metrics:
  annotations: tests/data/annotations/cotracker_backpack.json
