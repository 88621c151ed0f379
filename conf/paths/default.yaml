# Where data is read and caches and artifacts are written (not part of the config hash).
defaults:
  - _schema   # every key of the group's dataclass (gwcnn_repro/cli/schema.py)
  - _self_
data_dir: ${oc.env:GWCNN_DATA,data}
cache_dir: ${oc.env:GWCNN_CACHE,.cache/gwcnn}
# this job's artifacts (PNGs, learned D0, metrics.json) before they are logged to MLflow
output_dir: ${hydra:runtime.output_dir}
# Figure cells (conf/figure/) only: where their PNGs and README also go (null: only the run's
# artifacts), where they cache Γ, further Γ caches they may read but never write, and where a
# D0 they learn themselves is kept for the other figure jobs.
figures_dir: null
gamma_dir: ${paths.cache_dir}/gamma
gamma_readonly: []
figures_d0_dir: ${paths.cache_dir}/figures_d0
