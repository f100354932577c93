# Tiny SSP-Pose for tests and smoke runs: row D (everything on) with 128 observed points, a
# 256-point prior (farthest-point subsample of the shipped 1024-point prior) and narrow layers,
# so that a training step takes a fraction of a second on a CPU. Not for results.
name: tiny
model:
  direct: true
  prior: true
  sym_recon: true
  n_points: 128
  n_prior_points: 256
  gcn_widths: [16, 16, 32, 32, 64]
  pose_widths: [64, 32, 32]
  recon_widths: [32, 32]
  deform_widths: [32, 32]
  match_widths: [32, 32]
  dropout: 0.0
loss:
  sym_loss: true
  removal: true
train:
  batch_size: 8
  lr: 1.0e-3
  optimizer: ranger
  epochs: 2
  steps_per_epoch: 10
  anneal_start: 0.72
  warmup_steps: 2
  grad_clip: 5.0
  num_workers: 0
