# Ablation row A1 of the paper's Table II at the CPU width of configs/D_cpu.yaml (the shipped
# model's config): same points, prior size, 3D-GCN and head widths, optimiser, steps and batch, so
# rows A1..D_cpu compare the components under one training budget. Paper widths: configs/A1.yaml.
# Direct=yes  Prior=no  Sym.L=no  Sym.recon=no  Removal=no
# Direct only (FS-Net-style). Pose from the pose head.
name: A1_cpu
model:
  direct: true
  prior: false
  sym_recon: false
  n_points: 512
  n_prior_points: 256
  gcn_widths: [32, 32, 64, 64, 128]
  pose_widths: [256, 128, 128]
  recon_widths: [128, 64, 64]
  deform_widths: [128, 64]
  match_widths: [128, 64]
  dropout: 0.1
loss:
  sym_loss: false
  removal: false
train:
  batch_size: 32
  lr: 1.0e-3
  optimizer: ranger
  epochs: 3
  steps_per_epoch: 300
  anneal_start: 0.72
  warmup_steps: 100
  grad_clip: 5.0
  num_workers: 1
