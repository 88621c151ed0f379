# @package _global_
# An Optuna study over the search space of hydra.sweeper.params, resumed from its storage
# (hydra_plugins/gwcnn_optuna_sweeper); conf/hparams_search/ selects it and sets the study.
defaults:
  - override /hydra/sweeper: gwcnn_optuna
