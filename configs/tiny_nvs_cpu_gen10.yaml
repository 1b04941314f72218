# Makes: stage 10 (tried; see docs/training_history.md): the generator of the shipped stage-9 weights re-tuned on
# the geometry inference gives it: per sample with probability 0.6 the model's own depth at the solved per-view
# scales under the cameras distill.camera_solver solves from the shipped match head's correspondences
# (reprojection.geometry=solved), otherwise the data's geometry perturbed as stage 9 perturbed it. Only the
# generator (`nvs.*`) trains: the match head reads the aggregator's tokens and stays valid.
# Starts from the shipped float16 copy of stage 9 (the match head was trained on it).
#   distill render-dataset --scenes 288 --views 8 --size 126x126 --out data/train_ring2 --seed 7000 --renderer gl
#   data/train_gen10: links to data/train_ring2 (288 ring scenes), data/train_ring_mi (48), data/train_mvar_mi
#   (120) and 200 scenes of data/train_mvar drawn with random.Random(10) (scripts/reproduce_weights.py builds it)
#   distill train configs/tiny_nvs_cpu_gen10.yaml
out: runs/tiny_nvs_cpu_gen10
steps: 1500
batch_size: 2
seed: 41
checkpoint_every: 100
log_every: 10
device: auto
amp: true
gradient_checkpointing: false
threads: 1
data:
  path: data/train_gen10
  source_views: 4
  min_source_views: 2
  target_views: 2
model:
  kind: nvs
  config: tiny
  init: distill/assets/weights/tiny_nvs
  patch_pos_embed: sincos
  warp: true
  condition: reprojection
  train_only: nvs
reprojection:
  geometry: solved
  predicted_share: 0.6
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
  lr: 1.0e-4
  weight_decay: 0.05
  warmup_steps: 30
  min_lr_ratio: 0.1
  grad_clip: 1.0
