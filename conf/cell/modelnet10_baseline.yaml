# @package _global_
# MODELNET10's no-map baseline (ours, not in the paper): per-shape histograms of the same descriptors
# as the modelnet10 cell, logistic regression, on the same shapes, official split and CV folds
# (data.fold), so readers see what the GW map adds on ModelNet. No Γ, no CNN.
#   gwcnn-run -m cell=modelnet10_baseline data.fold='range(${profile.n_folds_modelnet})' profile=fast
defaults:
  - override /data: modelnet10
  - override /features: rigid
  - override /distance: geodesic
  - override /grid: regular
  - override /model: histogram
cell:
  name: modelnet10_baseline
  tables: [4]
