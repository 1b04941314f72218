# The camera head of the shipped tiny VGGTNVS, trained alone on the frozen rest of the model (model.train_only):
# no generative loss, so each step runs the model as VGGT on the source views only and the generator, the depth
# head and the aggregator keep their weights exactly (the generated views do not change).
#   distill render-dataset --scenes 32 --views 8 --size 126 126 --out data/train --seed 0
#   distill train configs/tiny_nvs_cpu_cameras.yaml
out: runs/tiny_nvs_cpu_cameras
steps: 4000
batch_size: 4
seed: 7
checkpoint_every: 200
log_every: 1
device: auto
amp: true
gradient_checkpointing: false
threads: 1
data:
  path: data/train
  source_views: 8
  min_source_views: 2
  target_views: 0
model:
  kind: nvs
  config: tiny
  init: distill/assets/weights/tiny_nvs
  warp: true
  train_only: camera_head
loss:
  photometric: 0.0
  target_depth: 0.0
  consistency: 0.0
  camera: 1.0
  depth: 0.0
  points: 0.0
optim:
  lr: 1.0e-3
  weight_decay: 0.05
  warmup_steps: 50
  min_lr_ratio: 0.05
  grad_clip: 1.0
