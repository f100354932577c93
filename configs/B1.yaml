# SSP-Pose ablation row B1 (paper Table II).
# Direct=no  Prior=yes  Sym.L=yes  Sym.recon=no  Removal=no
# Prior + Sym. loss. As A2 (pose by Umeyama + RANSAC) with the symmetry-aware
# coordinate loss (Eq. 8: min over 30 GT rotations about y for rotational samples, identity otherwise)
# and the symmetry-aware shape deformation loss (Eq. 7) in L_SP instead of SPD's
# correspondence loss.
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: B1
model:
  direct: false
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
