# @package _global_
# Tables 1-3 on the real SHREC'11 in about 2 h on 2 CPU cores (n = 500, 4 Siamese epochs, 1 seed).
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=shrec profile=fast   (all three tables)
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=table3 profile=fast  (one at a time)
#   ... profile.siamese_epochs=2                                          (the T3 rows below)
#
# Where it departs from the paper, and why:
# - n = 500 points (paper ~1000), 4 Siamese epochs (100), 100 classifier epochs (200), 1 seed
#   (add seeds later with profile.n_seeds=3: the finished seed 0 is skipped).
# - cold_refresh_every = 1: every Siamese epoch starts each shape's Γ cold (50 iterations, the
#   last 5 differentiated) instead of warm-starting it from the previous epoch (§3.2). With
#   warm starts the warm-chain loss fell (2.53 -> 1.38) while the cold maps that the
#   classifier sees got worse at every learned D0 (validation 5.96 -> 7.7-9.8), so selection
#   kept the initial grid (reports/shrec_tables.md). Refreshed epochs train the maps that are
#   evaluated; an epoch costs ~2.4x a warm one, hence 4 epochs instead of 8. This applies to the
#   cells of our protocol (metric_learning.protocol=cold: split10_learned, Table 2's extra row);
#   every learned cell of the paper's tables runs the paper's protocol and its warm chain
#   (cold_refresh_every = 0 in the cell), at every profile.
#
# Measured (reports/fast/table1-3.md, 2026-12-15, when split10_learned was also Table 3's first row
# and Table 3's other cells ran our protocol; one torch thread per job, two jobs at a time, the
# first 45 min shared with other work): the whole of Tables 1-3 took 1 h 46 min of wall time:
#   split16_learned 98 min (4 epochs of 480 shapes ~17 min each, then 600 cold maps at the
#   kept D0, 16 min); split10_learned 55 min (4 epochs of 300 ~12 min each; kept the initial
#   grid, so its maps were cached); split10_euclidean 59 min, split10_gc_cf 32 min, split10_gc
#   24 min, all three with profile.siamese_epochs=2 (the time left in the session: +~25 min each
#   for 4); split10_augmented 7 min (the D4 row's 8x images), split10_distorted 1 min (cached
#   maps); the no-map baselines under 1 min. A cold solve at n = 500 measured ~1.5 s/shape on
#   one thread under that load (0.44 s on an idle machine with two threads).
profile:
  name: fast
  n_seeds: 1
  n_points: 500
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
  siamese_epochs: 4
  # Table 4 on 2 cores: n = 256 (paper ~1000), 5 folds as in the paper, and per-class subsets
  # of the official splits (0: all of them): ModelNet10 30 train / 15 test of each class (300 /
  # 150 of 3,928 / 899), ModelNet40 10 / 5 (400 / 200 of 9,843 / 2,468). Measured: a cold Γ at
  # n = 256 costs ~1 s on one thread (the M^2 n products with M = 1024 dominate; ~26 Sinkhorn
  # steps per outer iteration), so the full sets' cold maps alone would take ~1.3 h
  # (ModelNet10) and ~3.4 h (ModelNet40) on 2 cores per D0, and each fold here gets 1 Siamese
  # epoch (paper 10; with cold_refresh_every = 1 it is cold: 50 iterations, the last 5
  # differentiated).
  n_points_modelnet: 256
  # ModelNet shape-cache entries keep the dense D (n = 256: 0.5 MB each)
  dense_d_modelnet: true
  n_folds_modelnet: 5
  modelnet10_train_per_class: 30
  modelnet10_test_per_class: 15
  modelnet40_train_per_class: 10
  modelnet40_test_per_class: 5
  siamese_epochs_modelnet: 1
  classifier_epochs: 100
  margin_shapes: 64
  val_pairs: 16
  # metric_learning.cold_refresh_every of the cold-protocol cells (the paper-protocol cells,
  # split16_learned and split10_learned_paper, set 0: they warm-start every epoch, §3.2)
  cold_refresh_every: 1
