# Stage 7 of the tiny VGGTNVS, phase 1 of 2: its geometry (issue 13 §3), with the conv patches' position features
# (model.patch_pos_embed: sincos, model/layers.py PatchPosition). Stage 6 (tiny_nvs_cpu_geometry.yaml) trained the
# same losses without them and its camera head stayed collapsed (every view after the first on one pose: the
# frames' camera tokens differed by 1-2 % of their norm), since RoPE puts no position into the tokens and a token
# that finds its content in the first frame cannot say where. The features start at zero, so step 0 is stage 5.
# VGGT's camera and depth losses on the source views only (no generative loss), ring and varied-rig data, 2-8 views.
#   distill render-dataset --scenes 32 --views 8 --size 126 126 --out data/train --seed 0
#   distill render-dataset --rig varied --scenes 96  --views 8 --sizes 126x126 112x168 168x112 --out data/train_varied  --seed 2000 --renderer gl
#   distill render-dataset --rig varied --scenes 160 --views 8 --sizes 126x126 112x168 168x112 --out data/train_varied2 --seed 2100 --renderer gl
#   distill render-dataset --rig varied --scenes 640 --views 8 --sizes 126x126 112x168 168x112 --out data/train_varied3 --seed 2300 --renderer gl
#   mkdir data/train_geometry2 && ln -s ../train/scene_* ../train_varied/scene_* ../train_varied2/scene_* ../train_varied3/scene_* data/train_geometry2/
#   distill train configs/tiny_nvs_cpu_geometry_pos.yaml
out: runs/tiny_nvs_cpu_geometry_pos
steps: 4000
batch_size: 2
seed: 17
checkpoint_every: 250
log_every: 10
device: auto
amp: true
gradient_checkpointing: false
threads: 1
data:
  path: data/train_geometry2
  source_views: 8
  min_source_views: 2
  target_views: 0
model:
  kind: nvs
  config: tiny
  init: distill/assets/weights/tiny_nvs
  warp: true
  condition: reprojection
  patch_pos_embed: sincos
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
