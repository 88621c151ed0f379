# @package _global_
# Every table of the paper (1-4): 11 distinct cells (the paper's 9 and our 2 no-map baselines)
# x profile.n_seeds. The cell shared by Tables 1, 2 and 3 (split10_learned) appears once and
# runs once per seed.
#   gwcnn-run -m experiment=paper profile=smoke hydra.sweep.dir=DIR     (CI, ~1 min)
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=paper profile=fast  (T4 needs issue 10)
#   gwcnn-report --tracking-uri sqlite:///mlflow.db --out reports/
sweep:
  name: paper
  tables: [1, 2, 3, 4]
hydra:
  sweeper:
    params:
      cell: split16_learned,split10_learned,split10_distorted,split10_augmented,split10_euclidean,split10_gc_cf,split10_gc,modelnet10,modelnet40,split16_baseline,split10_baseline
      seed: range(${profile.n_seeds})
