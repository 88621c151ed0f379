# ModelNet40 as 1024-point clouds, <class>/{train,test}/*.npy under $GWCNN_DATA/modelnet40_points
# (all 12,311 models, official 9,843 / 2,468 split; see ../shared/data/README.md).
# fold: null trains on the whole official train split; k in [0, n_folds) holds out the k-th
# fold of it for model selection. Either way the cell reports on the official test split.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
name: modelnet40
dataset: modelnet
root: ${paths.data_dir}/modelnet40_points
split: official
fold: null
n_folds: ${profile.n_folds_modelnet}
# at most this many shapes of each class from the official train / test split (0: all)
train_per_class: ${profile.modelnet40_train_per_class}
test_per_class: ${profile.modelnet40_test_per_class}
n_points: ${profile.n_points_modelnet}
# the dense D in the shape cache (false at profile=paper: lean entries, D from its eigenpairs)
dense_d: ${profile.dense_d_modelnet}
# Used only when dataset is "synthetic" (the smoke profile): the synthetic shapes in ModelNet's
# layout (<class>/{train,test}/<class>_NNNN.npy: float16 clouds of 1024 points), indexed by
# index_modelnet like the real data, folds included (4 train shapes per class: the smoke
# profile's 2 folds).
synthetic:
  classes: 3
  per_class: 6
  train: 4
  layout: modelnet_points
