# @package _global_
# MODELNET40's no-map baseline (ours, not in the paper): per-shape histograms of the same descriptors
# as the modelnet40 cell, logistic regression, on the same shapes, official split and CV folds
# (data.fold), so readers see what the GW map adds on ModelNet. No Γ, no CNN.
#   gwcnn-run -m cell=modelnet40_baseline data.fold='range(${profile.n_folds_modelnet})' profile=fast
defaults:
  - override /data: modelnet40
  - override /features: rigid
  - override /distance: geodesic
  - override /grid: regular
  - override /model: histogram
cell:
  name: modelnet40_baseline
  tables: [4]
