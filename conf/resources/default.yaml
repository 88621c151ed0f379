# What a job runs on (gwcnn_repro.train.config.ResourcesConfig); never part of the run hash, so
# changing any of these reruns nothing.
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
n_jobs: 1            # preprocessing workers per job (the launcher runs 2 jobs at once)
torch_threads: 1     # torch threads per job; null leaves torch's default
device: cpu          # cpu, cuda or cuda:N for the GW solves and the networks
progress: false      # tqdm bars
# Checkpoints of the Siamese stage and the classifier (gwcnn_repro/train/checkpoint.py), under
# paths.cache_dir/checkpoints/<run hash>/: saved at an epoch end once this many seconds passed
# since the last save (0: every epoch), at a stage's last epoch after 10 s of unsaved work, and
# on SIGTERM/SIGINT (so a stage shorter than this is redone after a kill, not resumed)
checkpoint_every_s: 60
# ... and between two steps of a Siamese epoch once this many seconds passed since the last save
# (0: epoch ends only), so a SIGKILL or a machine's end loses at most this much of a long epoch
checkpoint_within_epoch_s: 600
keep_checkpoints: false   # keep them when the run FINISHES (default: removed)
