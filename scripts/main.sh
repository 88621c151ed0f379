#!/usr/bin/env bash
# Set up the environment and run the main job: the sweep of every paper table (experiment=paper)
# through the Hydra/MLflow harness, then the report tables from the tracked runs.
#   bash scripts/main.sh                                # profile=smoke: synthetic, ~1-2 min
#   PROFILE=fast EXPERIMENT=shrec bash scripts/main.sh  # Tables 1-3 on the real SHREC'11
#                                                       # (needs GWCNN_DATA; ~2-3 h on 2 cores)
# Extra arguments go to gwcnn-run (Hydra overrides). Runs go to ./mlflow.db (or
# $MLFLOW_TRACKING_URI); rerunning the same command skips the finished ones.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
profile="${PROFILE:-smoke}"
experiment="${EXPERIMENT:-paper}"
uri="${MLFLOW_TRACKING_URI:-sqlite:///mlflow.db}"
gwcnn-run -m "experiment=$experiment" "profile=$profile" "hydra.sweep.dir=outputs/sweep-$profile" "$@"
gwcnn-report --tracking-uri "$uri" --out "outputs/report-$profile"
echo "report: outputs/report-$profile/README.md; browse: mlflow ui --backend-store-uri $uri"
