# The CNN of Fig. 6 (GWCNNClassifier): conv/BN/ReLU/pool per entry of `channels`, dropout, FC.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: gwcnn
channels: [16, 32, 64]
hidden: 128
dropout: 0.5
