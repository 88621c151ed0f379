#!/usr/bin/env bash
# Issue 16's evidence: split10_distorted at profile=fast, 3 seeds, exact GW products against
# factored D and factored D and D0. Resumable: rerunning skips the FINISHED runs.
set -uo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
export GWCNN_DATA="${GWCNN_DATA:-../shared/data}"
export MLFLOW_TRACKING_URI="${MLFLOW_TRACKING_URI:-sqlite:///outputs/d_rank/mlflow.db}"; mkdir -p outputs/d_rank
gwcnn-run -m cell=split10_distorted profile=fast seed=0,1,2 'solver.d_rank=null,auto' \
  hydra.sweep.dir=outputs/d_rank/sweep_d
gwcnn-run -m cell=split10_distorted profile=fast seed=0,1,2 solver.d_rank=auto solver.d0_rank=auto \
  hydra.sweep.dir=outputs/d_rank/sweep_dd0
echo "compare done rc=$?"
gwcnn-report --tracking-uri "$MLFLOW_TRACKING_URI" --compare solver.d_rank,solver.d0_rank --cell split10_distorted \
  --profile fast --out reports/d_rank_comparison.md
