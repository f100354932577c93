# Full SSP-Pose (row D) at half the paper's widths: 3D-GCN (64, 64, 128, 128, 256) = half of
# FS-Net's, heads half of configs/D.yaml's, with D_cpu's 512 observed points and 256-point prior.
# The capacity step from the shipped quarter width (configs/D_cpu.yaml) that a 2-core CPU can
# still train; configs/D.yaml is the paper's width (needs a GPU).
name: D_half
model:
  direct: true
  prior: true
  sym_recon: true
  n_points: 512
  n_prior_points: 256
  gcn_widths: [64, 64, 128, 128, 256]
  pose_widths: [512, 128, 128]
  recon_widths: [256, 128, 64]
  deform_widths: [256, 128]
  match_widths: [256, 128]
  dropout: 0.1
loss:
  sym_loss: true
  removal: true
train:
  batch_size: 32
  lr: 1.0e-3
  optimizer: ranger
  epochs: 4
  steps_per_epoch: 500
  anneal_start: 0.72
  warmup_steps: 100
  grad_clip: 5.0
  num_workers: 1
  precision: bf16
