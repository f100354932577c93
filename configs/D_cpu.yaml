# Full SSP-Pose (row D: Direct, Prior, Sym. loss, Sym. recon, Removal all on) at a width and point
# count a 2-core CPU can train: 512 observed points (the paper's 1024 cost 2x more per step
# here), a 256-point prior (farthest-point subsample of the shipped 1024-point prior), 3D-GCN
# widths a quarter of FS-Net's, narrower heads. The shipped checkpoint (ssp_pose/checkpoints/)
# uses this config; the paper's widths and points are configs/D.yaml (needs a GPU).
name: D_cpu
model:
  direct: true
  prior: true
  sym_recon: true
  n_points: 512
  n_prior_points: 256
  gcn_widths: [32, 32, 64, 64, 128]
  pose_widths: [256, 128, 128]
  recon_widths: [128, 64, 64]
  deform_widths: [128, 64]
  match_widths: [128, 64]
  dropout: 0.1
loss:
  sym_loss: true
  removal: true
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
