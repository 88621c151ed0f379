# @package _global_
# SHREC'11 split 10 / 10, GC + CF + WKS, geodesic, learned D0 under the paper's protocol
# (§3.2, §4: Γ warm-started from the previous epoch throughout, I = 5 warm iterations,
# permutation pairs, the D0 after the epoch with the smallest training loss; no validation
# pairs). The same shapes, split and settings as split10_learned, which runs our protocol.
# ONE cell in THREE tables, run once and reported by each (the paper's 90.3 / 0.87 is one run):
#   Table 1 (GWCNN, split 10): 90.3 % / 0.87
#   Table 2 (learned metric, the paper's protocol): 90.3 % / 0.87
#   Table 3 (GC, CF, WKS / geodesic): 90.3 % / 0.87
#   gwcnn-run cell=split10_learned_paper profile=fast
defaults:
  - override /data: shrec
  - override /features: gc_cf_wks
  - override /distance: geodesic
  - override /grid: learned
cell:
  name: split10_learned_paper
  tables: [1, 2, 3]
data:
  split: "10"
metric_learning:
  protocol: paper
  cold_refresh_every: 0   # the paper's warm chain (the fast profile refreshes cold-protocol cells)
