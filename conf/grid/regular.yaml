# Fixed regular grid metric, no learning (with trainer.augment_d4: Table 2's augmented row).
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: regular
size: ${profile.grid_size}
init: distorted
