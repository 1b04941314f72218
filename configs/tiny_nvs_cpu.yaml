# The shipped tiny VGGTNVS weights (distill/assets/weights/tiny_nvs), stage 1 of 4 (its README has the chain):
# the generator alone, trained on the CPU in 11 minutes.
#   distill render-dataset --scenes 32 --views 8 --size 126 126 --out data/train --seed 0
#   distill train configs/tiny_nvs_cpu.yaml
# Smaller steps than configs/tiny_nvs.yaml (batch 1, 3 sources + 2 targets, no target-depth head) so that a
# 2-core laptop gets through them; the consistency term uses the GL teacher on the dataset's depth (oracle).
out: runs/tiny_nvs_cpu
steps: 1500
batch_size: 1
seed: 0
checkpoint_every: 100
log_every: 1
device: auto
amp: true
gradient_checkpointing: false
threads: 1           # one torch thread: two oversubscribe a 2-core machine beside GL and Dr.Jit (20x slower)
data:
  path: data/train
  source_views: 3
  target_views: 2
model:
  kind: nvs
  config: tiny
  init: ""
  freeze_aggregator: false
loss:
  photometric: 1.0
  ssim_weight: 1.0
  target_depth: 0.0
  consistency: 0.5
  teacher_geometry: oracle
  teacher_depth: 0.0
  camera: 0.0
  depth: 0.0
  points: 0.0
optim:
  lr: 1.0e-3
  weight_decay: 0.05
  warmup_steps: 30
  min_lr_ratio: 0.05
  grad_clip: 1.0
