# Tiny SSP-Pose for tests and smoke runs: row D (everything on) with 256 observed points and
# narrow layers, so that a few training steps take seconds on a CPU. The prior keeps the
# dataset's 1024 points (contracts.md). Not for results.
name: tiny
model:
  direct: true
  prior: true
  sym_recon: true
  n_points: 256
  n_prior_points: 1024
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
  grad_clip: 5.0
  num_workers: 0
