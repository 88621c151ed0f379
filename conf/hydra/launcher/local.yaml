# The default launcher: joblib (hydra-joblib-launcher) on this machine, two jobs at a time on
# the 2-core machines this project runs on (each job's preprocessing and torch use
# resources.n_jobs / resources.torch_threads). More cores: hydra.launcher.n_jobs=N.
defaults:
  - joblib

n_jobs: 2
