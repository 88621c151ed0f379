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
# Used only when dataset is "synthetic" (the smoke profile), in the SHREC layout (no
# synthetic.layout key: it defaults to shrec, and leaving it out keeps the run hashes of the
# SHREC cells those of the runs already tracked).
synthetic:
  classes: 3
  per_class: 6
  train: 4
