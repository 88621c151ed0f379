# D: straight-line distances between the sampled points, normalised to max 1 (Table 3).
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: euclidean
