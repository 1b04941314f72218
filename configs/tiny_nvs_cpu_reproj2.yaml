# A stage-6 experiment, NOT shipped: stage 5 (configs/tiny_nvs_cpu_reproj.yaml) continued with the same objective
# at half the learning rate, 2,500 steps, 46 min on the CPU. Held-out (`distill eval --data data/eval`): oracle
# 23.23 dB whole / 32.81 consistency / TSED 0.528 (stage 5: 23.19 / 33.17 / 0.528), own geometry 16.75 / 18.57 /
# 0.500 (stage 5: 17.88 / 24.75 / 0.528): no better with the data's geometry and worse with its own, so stage 5
# ships. Kept as the recipe of that result.
#   distill train configs/tiny_nvs_cpu_reproj.yaml    # stage 5
#   distill train configs/tiny_nvs_cpu_reproj2.yaml   # this experiment
out: runs/tiny_nvs_cpu_reproj2
steps: 2500
batch_size: 2
seed: 6
checkpoint_every: 100
log_every: 1
device: auto
amp: true
gradient_checkpointing: false
threads: 1           # one torch thread: two oversubscribe a 2-core machine beside GL and Dr.Jit
data:
  path: data/train
  source_views: 4
  min_source_views: 1   # one photo in, novel views out: S drawn in 1..4 each step
  target_views: 2
model:
  kind: nvs
  config: tiny
  init: runs/tiny_nvs_cpu_reproj/model
  freeze_aggregator: false
  warp: true
  condition: reprojection
reprojection:
  geometry: mixed
  predicted_share: 0.25
  augment: 0.5
  scale_error: 0.1
  depth_noise: 0.01
  rotation_deg: 3.0
  translation: 0.03
  drop_view: 0.2
loss:
  photometric: 1.0
  ssim_weight: 1.0
  target_depth: 0.1
  consistency: 0.5
  teacher_geometry: oracle
  teacher_depth: 0.0
  camera: 1.0
  depth: 1.0
  points: 0.0
optim:
  lr: 1.5e-4
  weight_decay: 0.05
  warmup_steps: 20
  min_lr_ratio: 0.05
  grad_clip: 1.0
