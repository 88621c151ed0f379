# @package _global_
# Table 4, ModelNet40 as 1024-point clouds (all 12,311 models, official split; points only, so
# only point features: distance histogram, local PCA, height, conf/features/rigid.yaml; mu is
# each sample's share of the input points), learned D0 under the paper's protocol, the paper's
# ModelNet settings (§5): 10
# Siamese epochs, margin "auto" (see modelnet10.yaml), l2 1e-3, weight decay 1e-4, 5-fold
# cross-validation on the training set (data.fold); reported on the official test split.
#   Table 4 (GWCNN, ModelNet40): 74.6 % / 0.59
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=table4 profile=fast
#   GWCNN_DATA=../shared/data gwcnn-run cell=modelnet40 data.fold=0 profile=fast
defaults:
  - override /data: modelnet40
  - override /features: rigid
  - override /distance: geodesic
  - override /grid: learned
cell:
  name: modelnet40
  tables: [4]
metric_learning:
  epochs: ${profile.siamese_epochs_modelnet}
  margin: auto
  protocol: paper         # §4 as the paper ran it: warm chain, the smallest training loss kept
  cold_refresh_every: 0   # the paper's warm chain (the fast profile refreshes cold-protocol cells)
trainer:
  l2: 1e-3
  weight_decay: 1e-4
