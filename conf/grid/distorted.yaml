# Fixed distorted grid metric, no learning (Table 2).
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: distorted
size: ${profile.grid_size}
init: distorted
