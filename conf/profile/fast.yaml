# @package _global_
# Tables 1-3 on the real SHREC'11 in about 2 h on 2 CPU cores (n = 500, 4 Siamese epochs, 1 seed).
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=shrec profile=fast   (all three tables)
#   GWCNN_DATA=../shared/data gwcnn-run -m experiment=table3 profile=fast  (one at a time)
#
# Where it departs from the paper, and why:
# - n = 500 points (paper ~1000), 4 Siamese epochs (100), 100 classifier epochs (200), 1 seed
#   (add seeds later with profile.n_seeds=3: the finished seed 0 is skipped).
# - cold_refresh_every = 1: every Siamese epoch starts each shape's Γ cold (50 iterations, the
#   last 5 differentiated) instead of warm-starting it from the previous epoch (§3.2). With
#   warm starts the warm-chain loss fell (2.53 -> 1.38) while the cold maps that the
#   classifier sees got worse at every learned D0 (validation 5.96 -> 7.7-9.8), so selection
#   kept the initial grid (reports/shrec_tables.md). Refreshed epochs train the maps that are
#   evaluated; an epoch costs ~2.4x a warm one, hence 4 epochs instead of 8.
#
# Estimate (wall seconds on the whole 2-core machine; at n = 500 a cold 50-iteration solve is
# 0.44 s/shape and its 5-iteration backward 0.08 s): split-10 learned cell: auto margin 28 s,
# 4 cold epochs x 300 x 0.52 s = 620 s, 5 cold validations x 32 x 0.44 s = 70 s, maps at the
# kept D0 264 s, classifier 20 s: ~1,000 s; the split-16 cell ~1,400 s; four split-10 learned
# cells (GC+CF+WKS geodesic and Euclidean, GC+CF, GC) ~4,000 s; the fixed-grid cells reuse
# cached maps (~100 s, most of it the D4 row's 8x images). Preprocessing is cached once for all.
# Total ~5,500 s ~ 1.5 h for seed 0 with the two joblib workers busy.
profile:
  name: fast
  n_seeds: 1
  n_points: 500
  grid_size: 32
  alpha: 0.005
  n_iter_cold: 50
  n_iter_warm: 5
  siamese_epochs: 4
  siamese_epochs_modelnet: 2
  classifier_epochs: 100
  margin_shapes: 64
  val_pairs: 16
metric_learning:
  cold_refresh_every: 1
