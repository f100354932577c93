# SSP-Pose ablation row A3 (paper Table II).
# Direct=yes  Prior=yes  Sym.L=no  Sym.recon=no  Removal=no
# Direct + Prior. Pose head and deformation / matching heads on the shared encoder; pose
# from the pose head. Loss: lambda1 L_pose + lambda2 L_SP (SPD's traditional coordinate loss)
# + lambda5 L_con (consistency of the regressed pose with the predicted NOCS).
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: A3
model:
  direct: true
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
