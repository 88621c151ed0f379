# SHREC'11 (simplified, 600 meshes, 30 classes), MeshCNN layout under $GWCNN_DATA/shrec_16.
# split "16": the folders' 16 train / 4 test per class; "10": a seeded 10 / 10 draw per class.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
name: shrec
dataset: shrec
root: ${paths.data_dir}/shrec_16
split: "16"
fold: null
n_folds: 5
n_points: ${profile.n_points}
# > 0: a stratified, seeded share of the training split held out as "val": it selects the
# classifier's epoch and is what conf/hparams_search/ scores (the test split is never seen).
# 0 (the paper's protocol): no validation split, and the run hashes stay those of the runs
# already tracked (the key is hashed only when > 0).
val_fraction: 0
# Used only when dataset is "synthetic" (the smoke profile), in the SHREC layout (no
# synthetic.layout key: it defaults to shrec, and leaving it out keeps the run hashes of the
# SHREC cells those of the runs already tracked).
synthetic:
  classes: 3
  per_class: 6
  train: 4
