# SSP-Pose ablation row A2 (paper Table II).
# Direct=no  Prior=yes  Sym.L=no  Sym.recon=no  Removal=no
# Prior only (SPD-style). Encoder on points and prior + deformation and matching heads;
# no pose head. Pose solved from the predicted NOCS by Umeyama + RANSAC (SSPPose.predict /
# solve_pose_from_nocs), size = 2 max|P_prior + D| x scale. Loss: lambda2 L_SP with SPD's
# traditional smooth-L1 correspondence loss (GT rotation of bottle/bowl/can mapped to SPD's
# canonical one), Chamfer, entropy and deformation terms.
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: A2
model:
  direct: false
  prior: true
  sym_recon: false
loss:
  sym_loss: false
  removal: false
train:
  batch_size: 32
  lr: 1.0e-4
  optimizer: ranger
  epochs: 150
  steps_per_epoch: 1000
  anneal_start: 0.72
  grad_clip: 5.0
