# @package _global_
# SHREC'11 split 10 / 10, GC + CF + WKS, geodesic distances, learned D0 under our protocol
# (metric_learning.protocol=cold: the D0 kept has the smallest loss of fixed training pairs on
# cold maps, the initial grid competing; the profile's cold_refresh_every). Its twin under the
# paper's protocol is split10_learned_paper (Table 1's split-10 row and Table 3's GC+CF+WKS /
# geodesic row: every other learned cell of the paper's tables runs the paper's protocol).
#   Table 2 (learned metric, our protocol): 90.3 % / 0.87
#   gwcnn-run cell=split10_learned profile=fast
defaults:
  - override /data: shrec
  - override /features: gc_cf_wks
  - override /distance: geodesic
  - override /grid: learned
cell:
  name: split10_learned
  tables: [2]
data:
  split: "10"
