# @package _global_
# SHREC'11 split 10, GC + CF channels, geodesic, learned D0 under the paper's
# protocol, as Table 3's GC+CF+WKS/geodesic row (split10_learned_paper, Table 1's split-10 row)
# learns it: the rows differ only in features and distance.
#   Table 3 (GC, CF / geodesic): 89.3 % / 0.87
#   gwcnn-run cell=split10_gc_cf profile=fast
defaults:
  - override /data: shrec
  - override /features: gc_cf
  - override /distance: geodesic
  - override /grid: learned
cell:
  name: split10_gc_cf
  tables: [3]
data:
  split: "10"
metric_learning:
  protocol: paper
  cold_refresh_every: 0   # the paper's warm chain (the fast profile refreshes cold-protocol cells)
