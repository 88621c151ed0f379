# @package _global_
# Table 3: SHREC'11 split 10, input features and distances: GC+CF+WKS geodesic (the shared
# cell split10_learned_paper, Table 1's split-10 row, as in the paper: 90.3 / 0.87 in both),
# GC+CF+WKS Euclidean, GC+CF geodesic, GC geodesic. All learn D0 under the paper's protocol
# (metric_learning.protocol=paper), so the rows differ only in features and distance.
#   gwcnn-run -m experiment=table3 profile=fast
#   gwcnn-run -m experiment=table3 profile=smoke
sweep:
  name: table3
  tables: [3]
hydra:
  sweeper:
    params:
      cell: split10_learned_paper,split10_euclidean,split10_gc_cf,split10_gc
      seed: range(${profile.n_seeds})
