# @package _global_
# SHREC'11 split 16, GC + CF + WKS and geodesic D, NO map: histograms + logistic regression.
# An extra row of Table 1 (ours; the paper has no such row), on the same shapes, split and
# normalised descriptors as split16_learned, so readers see what the GW map adds.
#   gwcnn-run cell=split16_baseline profile=fast
defaults:
  - override /data: shrec
  - override /features: gc_cf_wks
  - override /distance: geodesic
  - override /grid: regular
  - override /model: histogram
cell:
  name: split16_baseline
  tables: [1]
data:
  split: "16"
