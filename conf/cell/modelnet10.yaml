# @package _global_
# Table 4, ModelNet10 (the official meshes, decimated to <= 1000 triangles; 4,827 of 4,899),
# learned D0 under the paper's protocol (metric_learning.protocol=paper), the paper's ModelNet
# settings (§5): the rigid features (distance histogram,
# local PCA, height: conf/features/rigid.yaml), 10 Siamese epochs (profile.siamese_epochs_modelnet),
# margin "auto" (the mean between-class image distance at the initial D0: the paper's 120 is
# "approximately the average distance between pairs from different classes" in its own units),
# l2 1e-3, weight decay 1e-4, and 5-fold cross-validation on the training set (data.fold: the
# held-out fold selects the classifier's epoch); reported on the official test split.
#   Table 4 (GWCNN, ModelNet10): 85.8 % / 0.74
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=table4 profile=fast     (all folds)
#   GWCNN_DATA=../shared/data gwcnn-run cell=modelnet10 data.fold=0 profile=fast
defaults:
  - override /data: modelnet10
  - override /features: rigid
  - override /distance: geodesic
  - override /grid: learned
cell:
  name: modelnet10
  tables: [4]
metric_learning:
  epochs: ${profile.siamese_epochs_modelnet}
  margin: auto
  protocol: paper         # §4 as the paper ran it: warm chain, the smallest training loss kept
  cold_refresh_every: 0   # the paper's warm chain (the fast profile refreshes cold-protocol cells)
trainer:
  l2: 1e-3
  weight_decay: 1e-4
