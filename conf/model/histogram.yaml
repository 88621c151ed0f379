# The no-map baseline (ours, gwcnn_repro.baseline): per-shape histograms of the normalised
# descriptors and of D's entries, classified by multinomial logistic regression. No Γ, no CNN:
# it shows what the GW map adds over the descriptors' distributions alone (Table 1's extra rows).
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
kind: histogram
bins: 32
C: 1.0
