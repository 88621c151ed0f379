# @package _global_
# CI smoke: every cell on the project's synthetic shapes, 50 points, an 8x8 grid, 2 Siamese
# epochs, a small CNN. Each data option names its stand-in in data.synthetic: the SHREC cells
# read 3 classes x 6 poses (4 train) in the SHREC layout (.obj files) through index_shrec, the
# ModelNet cells the same poses in the ModelNet layout (.off files) through index_modelnet. The
# whole `paper` experiment (9 cells x 2 seeds) takes about a minute on 2 cores. Its numbers say
# the pipeline runs, nothing about the paper. The cells keep their own data.name / data.split,
# so every cell stays its own run.
#   gwcnn-run -m experiment=paper profile=smoke hydra.sweep.dir=DIR
profile:
  name: smoke
  n_seeds: 2
  n_points: 50
  grid_size: 8
  alpha: 0.01
  n_iter_cold: 20
  n_iter_warm: 3
  # GW products with the metrics dense (exact); fast and paper factor them (solver.d_rank)
  d_rank: null
  d0_rank: null
  siamese_epochs: 2
  n_points_modelnet: ${profile.n_points}
  # ModelNet shape-cache entries keep the dense D
  dense_d_modelnet: true
  n_folds_modelnet: 2
  # ModelNet per-class subsets of the official train / test splits (0: all of them)
  modelnet10_train_per_class: 0
  modelnet10_test_per_class: 0
  modelnet40_train_per_class: 0
  modelnet40_test_per_class: 0
  siamese_epochs_modelnet: 2
  classifier_epochs: 20
  margin_shapes: 6
  val_pairs: 6
  # metric_learning.cold_refresh_every of the cold-protocol cells (0: never)
  cold_refresh_every: 0
data:
  dataset: synthetic
  root: null
metric_learning:
  lr: 0.05
  pairs_per_step: 3
trainer:
  batch_size: 8
  lr: 3e-3
model:
  channels: [8, 16]
  hidden: 32
