# @package _global_
# Optuna search of the classifier's Adam step size and weight decay on a SHREC'11 cell, scored
# by the validation cross-entropy at the kept classifier epoch (val_loss; the epoch is the
# first of best validation accuracy) on a stratified, seeded 20 % of the training split
# (data.val_fraction); the test split never enters the score. Not the validation accuracy:
# on split 10's 60 validation shapes it saturates (1.0 in 5 of 8 trials of this search on
# split10_distorted at profile=fast, Dec 2026: a five-way tie at the top). The study is kept
# in optuna.db beside the SQLite MLflow store, under a fixed name, so a rerun of the same
# command resumes it: finished trials are kept, a killed one is launched again with its own
# params, and only the trials left run (hydra_plugins/gwcnn_optuna_sweeper).
#   GWCNN_DATA=../shared/data gwcnn-run -m hparams_search=shrec_lr cell=split10_distorted profile=fast
#   ... hydra.sweeper.n_trials=20      (a larger study: the 8 done are kept)
#   ... hydra.sweeper.study_name=NAME  (a new study; also needed for another cell or profile)
# The best trial is logged and written to <sweep dir>/optimization_results.yaml. The tuned
# runs hang under the parent `hparams_search_shrec_lr · <profile> · <id>`, tagged
# experiment=hparams_search_shrec_lr; their data.val_fraction > 0 gives them their own run
# hashes, apart from the table's runs. Each trial is one run of seed 0 (`seed`).
defaults:
  - override /sweeper: optuna

optimized_metric: val_loss

data:
  val_fraction: 0.2

sweep:
  name: hparams_search_shrec_lr
  tables: []

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: shrec_lr
    # null: optuna.db beside the MLflow store of tracking.uri (sqlite:///...)
    storage: null
    n_trials: 8
    # two trials at a time (the joblib launcher's two jobs on 2 cores)
    n_jobs: 2
    sampler:
      _target_: optuna.samplers.TPESampler
      # trial k samples with seed + k: a resumed study never redraws a trial it has
      seed: 0
      n_startup_trials: 4
    params:
      trainer.lr: tag(log, interval(1e-4, 1e-2))
      trainer.weight_decay: tag(log, interval(1e-6, 1e-3))
