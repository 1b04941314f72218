# The shipped tiny VGGTNVS weights (distill/assets/weights/tiny_nvs), stage 3 of 4: the stage-2 model
# (configs/tiny_nvs_cpu_stage2.yaml) with the warp blend switched on (model.warp: the source pixels its own target
# depth points at, weighed per pixel against the generated colour), trained end to end on the CPU.
#   distill render-dataset --scenes 32 --views 8 --size 126 126 --out data/train --seed 0
#   distill train configs/tiny_nvs_cpu.yaml          # stage 1: the generator alone
#   distill train configs/tiny_nvs_cpu_stage2.yaml   # stage 2: + VGGT's camera and depth losses
#   distill train configs/tiny_nvs_cpu_warp.yaml     # stage 3: + the warp blend
out: runs/tiny_nvs_cpu_warp
steps: 2500
batch_size: 2
seed: 2
checkpoint_every: 100
log_every: 1
device: auto
amp: true
gradient_checkpointing: false
threads: 1           # one torch thread: two oversubscribe a 2-core machine beside GL and Dr.Jit
data:
  path: data/train
  source_views: 4
  target_views: 2
model:
  kind: nvs
  config: tiny
  init: runs/tiny_nvs_cpu_stage2/model
  freeze_aggregator: false
  warp: true
  warp_cameras: data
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
  lr: 5.0e-4
  weight_decay: 0.05
  warmup_steps: 50
  min_lr_ratio: 0.05
  grad_clip: 1.0
