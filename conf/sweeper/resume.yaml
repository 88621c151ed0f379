# @package _global_
# The sweeper of `gwcnn-run -m`: Hydra's basic sweeper minus the jobs FINISHED in the store (a
# rerun launches only what is left; hydra_plugins/gwcnn_resume_sweeper). A group of its own,
# not an override in config.yaml, so that conf/hparams_search/ can swap in its sweeper (Hydra
# keeps the first override of a group, and the primary config's come first).
defaults:
  - override /hydra/sweeper: resume
