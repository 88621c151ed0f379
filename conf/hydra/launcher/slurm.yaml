# SLURM through hydra-submitit-launcher (pip install -e ".[slurm]"): one SLURM job per cell x
# seed. The MLflow store must be reachable from the nodes (a shared-filesystem SQLite file works
# for a few jobs; a team `mlflow server` for many: tracking.uri=http://HOST:5000).
#   gwcnn-run -m experiment=paper profile=fast hydra/launcher=slurm hydra.launcher.partition=P
# hydra/launcher=submitit_local runs the same jobs as local submitit processes, for testing
# (tests/test_harness_launchers.py), with the plugin's defaults as they are: a conf file of that
# name would shadow the plugin's schema, which Hydra 1.3 still merges with a deprecation warning
# on every run. Its timeout_min is 60 (a `fast` cell takes up to ~25 min; a `paper` cell hours:
# add hydra.launcher.timeout_min=720), and it starts every job of the sweep at once (no
# parallelism limit; cpus_per_task / mem_gb are not enforced locally), so sweep a few jobs.
defaults:
  - submitit_slurm

timeout_min: 720
# Requeue: SLURM sends USR2 signal_delay_s (120 s) before the time limit; gwcnn-run checkpoints
# at the next safe point (a Siamese step, a classifier epoch), then submitit calls the
# launcher's checkpoint() and requeues the job, which resumes from the checkpoint in the same
# MLflow run (gwcnn_repro/train/checkpoint.py; tests/test_checkpoint_resume.py runs this path
# with submitit_local). At most this many timeouts per job (a USR2 well before the limit counts
# as a preemption, not a timeout). A plain SIGTERM (scancel, preemption without USR2) also
# checkpoints and ends the run KILLED; a rerun of the sweep resumes it.
max_num_timeout: 3
cpus_per_task: 2
tasks_per_node: 1
mem_gb: 16
nodes: 1
