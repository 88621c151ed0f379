# D0 learned by the Siamese stage (paper §4), starting from `init`.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: learned
size: ${profile.grid_size}
init: distorted
