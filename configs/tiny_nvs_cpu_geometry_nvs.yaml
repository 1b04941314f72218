# Stage 6 of the tiny VGGTNVS, phase 2 of 2: the generator re-tuned on phase 1's tokens
# (configs/tiny_nvs_cpu_geometry.yaml). Only the generative head (nvs.*) trains: the aggregator and the camera and
# depth heads keep phase 1's weights exactly, so the geometry tables of phase 1 hold. Otherwise stage 5's recipe
# (configs/tiny_nvs_cpu_reproj.yaml) on phase 1's ring + varied-rig data.
#   (phase 1, then)  distill train configs/tiny_nvs_cpu_geometry_nvs.yaml
#   and longer:      distill train configs/tiny_nvs_cpu_geometry_nvs.yaml steps=1600 --extend
# Result (800 + 800 steps): better on the varied held-out split, worse on the ring split than stage 5, so not
# shipped (tables in distill/assets/weights/tiny_nvs/README.md).
out: runs/tiny_nvs_cpu_geometry_nvs
steps: 800
batch_size: 2
seed: 13
checkpoint_every: 100
log_every: 1
device: auto
amp: true
gradient_checkpointing: false
threads: 1
data:
  path: data/train_geometry
  source_views: 4
  min_source_views: 1
  target_views: 2
model:
  kind: nvs
  config: tiny
  init: runs/tiny_nvs_cpu_geometry/model
  warp: true
  condition: reprojection
  train_only: nvs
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
  camera: 0.0
  depth: 0.0
  points: 0.0
optim:
  lr: 3.0e-4
  weight_decay: 0.05
  warmup_steps: 30
  min_lr_ratio: 0.05
  grad_clip: 1.0
