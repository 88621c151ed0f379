# gwcnn-run's primary config: one cell x seed of the paper's tables.
#
#   gwcnn-run cell=split10_distorted profile=smoke            # one configuration
#   gwcnn-run -m experiment=paper profile=smoke hydra.sweep.dir=DIR   # every table
#
# Composition order (later wins): the groups' defaults, then the cell (what a table compares:
# dataset, features, distances, grid, augmentation), then the profile (the scale: points, grid
# size, epochs, seeds; smoke also swaps in synthetic data), then the experiment (which cells and
# seeds a sweep runs). Scale knobs that a cell must change (ModelNet's 10 Siamese epochs) are
# read from ${profile.*} by interpolation, so the cell can pick another one.
defaults:
  - _self_
  - data: shrec
  - features: gc_cf_wks
  - distance: geodesic
  - grid: learned
  - solver: paper
  - metric_learning: siamese
  - model: gwcnn
  - trainer: default
  - resources: default
  - tracking: mlflow
  - paths: default
  - cell: split10_learned
  # a figure of the paper (conf/figure/), drawn from the cell's data instead of running it
  - figure: null
  - profile: paper
  - experiment: null
  # Hydra's basic sweeper minus the jobs FINISHED in the store (a rerun launches only what is
  # left); hparams_search files select sweeper=optuna (conf/sweeper/)
  - sweeper: resume
  # an Optuna search over a cell's settings (conf/hparams_search/), e.g. hparams_search=shrec_lr
  - hparams_search: null
  - override hydra/launcher: local

seed: 0

# A metric of the job's run (e.g. val_accuracy) that gwcnn-run returns to a search's sweeper
# instead of its summary; conf/hparams_search/ sets it. null: the summary.
optimized_metric: null

# What a sweep covers; experiment files set it. A cell's child run is nested under the parent
# run of its first table in `tables` (or of its own first table outside any experiment).
sweep:
  name: single
  tables: []

hydra:
  job:
    name: gwcnn-run
    chdir: false
  callbacks:
    tracking:
      # Creates the MLflow store and the parent runs before any job starts, closes the parents
      # after the last one (gwcnn_repro/tracking/callback.py).
      _target_: gwcnn_repro.tracking.callback.TrackingCallback
