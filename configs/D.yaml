# SSP-Pose ablation row D (paper Table II).
# Direct=yes  Prior=yes  Sym.L=yes  Sym.recon=yes  Removal=yes
# Full SSP-Pose. C + outlier removal: the reconstruction head's inlier mask is supervised
# (L_mask, GT inlier = |p - (L R c + t)| <= 0.1 m) and L_SP, L_con, L_recon are taken on GT
# inliers only. Loss: lambda1 L_pose + lambda2 L_SP + lambda3 L_mask + lambda4 L_recon
# + lambda5 L_con, lambda = (8, 10, 1, 1, 1). Inference runs the encoder + pose head only.
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: D
model:
  direct: true
  prior: true
  sym_recon: true
loss:
  sym_loss: true
  removal: true
train:
  batch_size: 32
  lr: 1.0e-4
  optimizer: ranger
  epochs: 150
  steps_per_epoch: 1000
  anneal_start: 0.72
  grad_clip: 5.0
