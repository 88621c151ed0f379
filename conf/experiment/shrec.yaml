# @package _global_
# Tables 1-3 together: the ten SHREC'11 cells, each run once per seed and reported by every
# table it belongs to (split10_learned_paper is T1 split 10 = T2 learned under the paper's
# protocol = T3 GC+CF+WKS geodesic; split10_learned is T2 learned under ours).
# The cells are listed longest first, so the two joblib workers finish close together.
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=shrec profile=fast
#   gwcnn-run -m experiment=shrec profile=smoke
sweep:
  name: shrec
  tables: [1, 2, 3]
hydra:
  sweeper:
    params:
      cell: split16_learned,split10_learned_paper,split10_learned,split10_euclidean,split10_gc_cf,split10_gc,split10_augmented,split10_distorted,split16_baseline,split10_baseline
      seed: range(${profile.n_seeds})
