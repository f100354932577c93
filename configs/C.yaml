# SSP-Pose ablation row C (paper Table II).
# Direct=yes  Prior=yes  Sym.L=yes  Sym.recon=yes  Removal=no
# B2 + Sym. recon. Adds the reconstruction head: per point its mirrored point under the
# sample's symmetry type (Eq. 5-6, target built with the GT pose). No outlier removal: the
# inlier mask is not supervised and every point-wise loss uses all points (the coordinate
# loss all points with a NOCS value). Loss: lambda1 L_pose + lambda2 L_SP + lambda4 L_recon
# + lambda5 L_con.
# Everything not listed here takes the defaults of ssp_pose/config.py (paper values).
name: C
model:
  direct: true
  prior: true
  sym_recon: true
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
