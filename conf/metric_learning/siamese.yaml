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
# How the stage runs and which D0 it keeps (gwcnn_repro/train/metric_learning.py):
#   cold   (ours) cold validation pairs select the D0 (the initial grid competes as epoch 0);
#          cold_refresh_every and pairs=balanced apply
#   paper  §4 as written: warm starts from the previous epoch throughout (cold_refresh_every
#          must be 0), permutation pairs, the D0 after the epoch with the smallest training
#          loss; no validation pairs are scored (val_pairs unused)
# A cell sets it (split16_learned, split10_learned_paper: paper); conf/README.md says how each
# protocol builds the classifier's train and test images.
protocol: cold
# protocol cold: fixed training pairs scored on cold maps every epoch; the D0 kept has the
# smallest such loss
val_pairs: ${profile.val_pairs}
# protocol cold: drop the warm store every k epochs (0: never); a scale knob of the profile,
# which a paper-protocol cell sets to 0
cold_refresh_every: ${profile.cold_refresh_every}
