# @package _global_
# The paper's settings (§5): n = 1000 points, 32x32 grid, alpha = 0.005, 50 cold / 5 warm
# iterations, 100 Siamese epochs (10 on ModelNet), 200 classifier epochs.
# On 2 CPU cores this is days per table (the paper: 12 h Siamese on a 2017 GPU for SHREC'11).
#   gwcnn-run -m experiment=paper profile=paper
profile:
  name: paper
  n_seeds: 3
  n_points: 1000
  grid_size: 32
  alpha: 0.005
  n_iter_cold: 50
  n_iter_warm: 5
  # GW products with D (and a fixed D0) factored at rank auto (relative Frobenius error
  # <= solver.d_rank_tol = 0.5 %): within the seeds' spread of the exact solve on
  # split10_distorted at profile=fast, 3 seeds (reports/d_rank_comparison.md: accuracy
  # 94.4 +- 1.4 exact, 94.3 +- 1.2 factored D, 94.7 +- 1.5 D and D0). Exact solve:
  # profile.d_rank=null profile.d0_rank=null (or solver.d_rank=null solver.d0_rank=null).
  d_rank: auto
  d0_rank: auto
  siamese_epochs: 100
  n_points_modelnet: 1000
  # ModelNet shape-cache entries without the dense D (data.dense_d): 0.58 MB instead of
  # 8.6 MB at n = 1000, so ModelNet10 + 40 take ~10 GB of cache, not ~147 GB (the disk has
  # ~58 GB); D, where needed, from the stored eigenpairs. SHREC'11 keeps it (its runs did).
  dense_d_modelnet: false
  n_folds_modelnet: 5
  # ModelNet per-class subsets of the official train / test splits (0: all of them)
  modelnet10_train_per_class: 0
  modelnet10_test_per_class: 0
  modelnet40_train_per_class: 0
  modelnet40_test_per_class: 0
  siamese_epochs_modelnet: 10
  classifier_epochs: 200
  margin_shapes: 64
  val_pairs: 32
  # metric_learning.cold_refresh_every of the cold-protocol cells (0: never)
  cold_refresh_every: 0
