# SSP-Pose ablation row A1 (paper Table II).
# Direct=yes  Prior=no  Sym.L=no  Sym.recon=no  Removal=no
# Direct only (FS-Net-style baseline). Encoder + pose regression head; no shape prior,
# no deformation / matching head, no reconstruction head. Pose from the pose head.
# Loss: lambda1 L_pose only.
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: A1
model:
  direct: true
  prior: false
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
