# MLflow tracking: one experiment; a parent run per table, a child run per cell x seed.
# Default store: an embedded SQLite file in the working directory; MLFLOW_TRACKING_URI wins.
uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///mlflow.db}
experiment: gwcnn
# The parent runs of one sweep share this key; null: gwcnn-run fills in the sweep (or run)
# directory. Not part of the config hash.
group: null
# The command that reproduces this job; null: gwcnn-run fills it in.
command: null
# Figure cells (conf/figure/) only: the store whose split10_learned run lends Figs. 7-9 its
# learned D0 (figure.d0=auto); null: uri. Not part of the config hash.
d0_uri: null
# MLflow's system metrics (psutil: CPU, memory, disk, network as system/* every 10 s) while a
# child runs (mlflow.start_run(log_system_metrics=...)). Not part of the config hash.
system_metrics: true
