# SSP-Pose ablation row B2 (paper Table II).
# Direct=yes  Prior=yes  Sym.L=yes  Sym.recon=no  Removal=no
# Direct + Prior + Sym. loss. As A3 with the symmetry-aware L_SP (Eq. 7, 8).
# Loss: lambda1 L_pose + lambda2 L_SP + lambda5 L_con.
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: B2
model:
  direct: true
  prior: true
  sym_recon: false
loss:
  sym_loss: true
  removal: false
train:
  batch_size: 32
  lr: 1.0e-4
  optimizer: ranger
  epochs: 150
  steps_per_epoch: 1000
  anneal_start: 0.72
  grad_clip: 5.0
