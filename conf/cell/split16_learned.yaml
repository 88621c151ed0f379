# @package _global_
# SHREC'11 split 16 / 4 (the MeshCNN folders), GC + CF + WKS, geodesic, learned D0 under the
# paper's protocol (§3.2, §4: Γ warm-started from the previous epoch throughout, I = 5 warm
# iterations, permutation pairs, the D0 after the epoch with the smallest training loss).
#   Table 1 (GWCNN, split 16): 96.6 % / 0.96
#   gwcnn-run cell=split16_learned profile=fast
defaults:
  - override /data: shrec
  - override /features: gc_cf_wks
  - override /distance: geodesic
  - override /grid: learned
cell:
  name: split16_learned
  tables: [1]
data:
  split: "16"
metric_learning:
  protocol: paper
  cold_refresh_every: 0   # the paper's warm chain (the fast profile refreshes cold-protocol cells)
