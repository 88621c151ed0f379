# @package _global_
# Every table of the paper (1-4): 14 distinct cells (the paper's 9, Table 2's learned row under
# our protocol too, and our 4 no-map baselines: SHREC'11 splits 16 and 10, ModelNet10, ModelNet40)
# x profile.n_seeds. A cell shared by several tables
# (split10_learned_paper: 1, 2 and 3) appears once and runs once per seed.
#   gwcnn-run -m experiment=paper profile=smoke hydra.sweep.dir=DIR     (CI, ~1 min)
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=paper profile=fast  (T4 needs issue 10)
#   gwcnn-report --tracking-uri sqlite:///mlflow.db --out reports/
sweep:
  name: paper
  tables: [1, 2, 3, 4]
hydra:
  sweeper:
    params:
      cell: split16_learned,split10_learned_paper,split10_learned,split10_distorted,split10_augmented,split10_euclidean,split10_gc_cf,split10_gc,modelnet10,modelnet40,split16_baseline,split10_baseline,modelnet10_baseline,modelnet40_baseline
      seed: range(${profile.n_seeds})
