# Geometry-only training of the `tiny` VGGT (depth + camera losses on the source views).
out: runs/tiny_vggt_depth
steps: 1000
batch_size: 2
checkpoint_every: 100
data:
  path: data/train
  source_views: 4
  target_views: 0
model:
  kind: vggt
  config: tiny
loss:
  depth: 1.0
  camera: 1.0
  points: 0.0
optim:
  lr: 3.0e-4
  warmup_steps: 50
