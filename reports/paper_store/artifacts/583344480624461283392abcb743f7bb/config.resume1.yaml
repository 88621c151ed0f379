seed: 0
optimized_metric: null
sweep:
  name: single
  tables: []
data:
  name: modelnet10
  dataset: modelnet
  root: $GWCNN_DATA/modelnet10
  split: official
  fold: 3
  n_folds: 5
  n_points: 1000
  train_fraction: 0.5
  train_per_class: 0
  test_per_class: 0
  val_fraction: 0.0
  synthetic:
    classes: 3
    per_class: 6
    train: 4
    layout: modelnet
  dense_d: false
features:
  prepare:
  - dhist
  - pca
  - height
  use:
  - dhist
  - pca
  - height
  normalize: quantile
distance:
  kind: geodesic
grid:
  kind: learned
  size: 32
  init: distorted
solver:
  alpha: 0.005
  n_iter_cold: 50
  n_iter_warm: 5
  n_iter_grad: null
  eta: 1.0
  sinkhorn_tol: 1.0e-06
  sinkhorn_max_iter: 2000
  store_dtype: float16
  d_rank: auto
  d_rank_tol: 0.005
  d0_rank: auto
metric_learning:
  epochs: 10
  margin: auto
  margin_shapes: 64
  lr: 0.01
  pairs_per_step: 8
  val_pairs: 32
  cold_refresh_every: 0
  pairs: permutation
  store_backing: disk
  protocol: paper
model:
  kind: gwcnn
  channels:
  - 16
  - 32
  - 64
  hidden: 128
  dropout: 0.5
  bins: 32
  C: 1.0
trainer:
  epochs: 200
  batch_size: 32
  lr: 0.001
  l1: 0.0001
  l2: 0.001
  weight_decay: 0.0001
  augment_d4: false
  finetune_epochs: 0
  finetune_lr: 0.0001
resources:
  n_jobs: 1
  torch_threads: 1
  device: cpu
  progress: false
  checkpoint_every_s: 60
  checkpoint_within_epoch_s: 600
  keep_checkpoints: false
tracking:
  uri: sqlite:///../runs/paper/mlflow.db
  experiment: gwcnn
  group: ../runs/paper/sweeps/g2_mn10_folds/lane1
  command: gwcnn-run profile=paper cell=modelnet10 seed=0 data.fold=3
  d0_uri: null
  system_metrics: true
paths:
  data_dir: $GWCNN_DATA
  cache_dir: ../cache
  output_dir: ../runs/paper/sweeps/g2_mn10_folds/lane1/2
  figures_dir: null
  gamma_dir: ../cache/gamma
  gamma_readonly: []
  figures_d0_dir: ../cache/figures_d0
cell:
  name: modelnet10
  tables:
  - 4
profile:
  name: paper
  n_seeds: 3
  n_points: 1000
  grid_size: 32
  alpha: 0.005
  n_iter_cold: 50
  n_iter_warm: 5
  d_rank: auto
  d0_rank: auto
  siamese_epochs: 100
  n_points_modelnet: 1000
  dense_d_modelnet: false
  n_folds_modelnet: 5
  modelnet10_train_per_class: 0
  modelnet10_test_per_class: 0
  modelnet40_train_per_class: 0
  modelnet40_test_per_class: 0
  siamese_epochs_modelnet: 10
  classifier_epochs: 200
  margin_shapes: 64
  val_pairs: 32
  cold_refresh_every: 0
