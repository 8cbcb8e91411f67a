# Training data for the enhancement networks from the demo's oracle (the physically rendered
# gold bangle): 4 shards of 8 samples at 64 px. Each shard is one keyed artifact, so a stopped
# sweep resumes and a larger grid reuses the shards it has.
#   flow sweep configs/datagen.yaml
#   flow train all configs/datagen.yaml --tiny --steps 200     # CPU-sized networks
#   flow train f_br configs/datagen.yaml --base /path/to/stable-diffusion --device cuda
base: demo.yaml
set:
  scene.frames: 24
  datagen.samples: 8
  datagen.size: 64
until: datagen
grid:
  datagen.shard: [0, 1, 2, 3]
