# Stage 6 of the tiny VGGTNVS (tried, not shipped: see distill/assets/weights/tiny_nvs/README.md), phase 1 of 2: its geometry (issue 13 §3). VGGT's camera and depth losses on
# the source views only (no generative loss, so each step runs the model as VGGT and the generator keeps its
# weights), on ring and varied-rig data with 2-8 views per sample; the aggregator trains, so phase 2
# (tiny_nvs_cpu_geometry_nvs.yaml) re-tunes the generator on the new tokens with the geometry frozen.
#   distill render-dataset --scenes 32 --views 8 --size 126 126 --out data/train --seed 0
#   distill render-dataset --rig varied --scenes 96 --views 8 --sizes 126x126 112x168 168x112 --out data/train_varied --seed 2000
#   distill render-dataset --rig varied --scenes 160 --views 8 --sizes 126x126 112x168 168x112 --out data/train_varied2 --seed 2100
#   mkdir data/train_geometry && ln -s ../train/scene_* ../train_varied/scene_* ../train_varied2/scene_* data/train_geometry/
#   distill train configs/tiny_nvs_cpu_geometry.yaml
out: runs/tiny_nvs_cpu_geometry
steps: 6000
batch_size: 2
seed: 11
checkpoint_every: 250
log_every: 10
device: auto
amp: true
gradient_checkpointing: false
threads: 1
data:
  path: data/train_geometry
  source_views: 8
  min_source_views: 2
  target_views: 0
model:
  kind: nvs
  config: tiny
  init: distill/assets/weights/tiny_nvs
  warp: true
  condition: reprojection
  train_only: aggregator,camera_head,depth_head
loss:
  photometric: 0.0
  target_depth: 0.0
  consistency: 0.0
  camera: 5.0
  depth: 1.0
  points: 0.0
optim:
  lr: 5.0e-4
  weight_decay: 0.05
  warmup_steps: 200
  min_lr_ratio: 0.05
  grad_clip: 1.0
