# D: graph geodesics on the k-NN graph of the sampled points, normalised to max 1.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: geodesic
