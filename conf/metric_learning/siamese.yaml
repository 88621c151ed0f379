# Siamese metric learning of D0, Eq. (3) (MetricLearningConfig). Used when grid.kind is learned.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
epochs: ${profile.siamese_epochs}
# m of Eq. (3): a number or "auto" (mean distance between different-class images at the initial
# D0; the paper's 50 on SHREC'11 and 120 on ModelNet are "about the average" such distance).
margin: auto
margin_shapes: ${profile.margin_shapes}
lr: 0.01
pairs_per_step: 8
# fixed training pairs scored on cold maps every epoch; the D0 kept has the smallest such loss
val_pairs: ${profile.val_pairs}
cold_refresh_every: 0
