#!/usr/bin/env bash
# Issue 18: Tables 1-4 at profile=paper, in the order the issue asks, resumable across sessions.
#
#   GWCNN_DATA=../shared/data bash scripts/paper_runs.sh            # all groups, in order
#   GWCNN_DATA=../shared/data bash scripts/paper_runs.sh 1 3        # only groups 1 and 3
#
# Rerunning the same command skips every cell x seed (x fold) already FINISHED, and a run that was
# killed (SIGTERM / SIGKILL / a session's end) goes on in the same MLflow run from its last
# epoch checkpoint. Run it from a clone at a fixed commit, so edits cannot change a running job:
#   git clone . ../paper && cd ../paper && bash scripts/setup.sh
#   STORE=/abs/path/mlflow.db GWCNN_CACHE=/abs/cache nohup bash scripts/paper_runs.sh &
# Tables go to $REPORTS (default reports/; the fast profile's are in reports/fast/) after each
# group, the claims report (reports/claims.md) too.
#
# Groups (issue 18, "Runs at profile=paper"):
#   1. Tables 1 and 2 on SHREC'11: split 16 and split 10 learned under both protocols, distorted,
#      D4-augmented, the no-map baselines. 3 seeds for split 10's learned (paper protocol),
#      distorted and baseline cells; 1 for the rest. Cheap cells first.
#   2. Table 4, ModelNet10: the full official split that $GWCNN_DATA has, 5 folds, + no-map.
#   3. Table 3 on SHREC'11: Euclidean, GC+CF, GC (one seed; GC+CF+WKS geodesic is split10_learned).
#   4. Table 4, ModelNet40: the full official split, folds 0.. as many as fit, + no-map.
set -uo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
export GWCNN_DATA="${GWCNN_DATA:-../shared/data}"
store="${STORE:-$PWD/outputs/paper/mlflow.db}"
mkdir -p "$(dirname "$store")"
export MLFLOW_TRACKING_URI="sqlite:///$store"
reports="${REPORTS:-reports}"
sweeps="$(dirname "$store")/sweeps"
groups=("$@")
[ ${#groups[@]} -eq 0 ] && groups=(1 2 3 4)

sweep() {  # name, overrides...
  local name=$1; shift
  echo "=== $(date -u +%FT%TZ) sweep $name: $*"
  gwcnn-run -m profile=paper "$@" "hydra.sweep.dir=$sweeps/$name" || echo "sweep $name: rc=$?"
}

report() {
  gwcnn-report --tracking-uri "$MLFLOW_TRACKING_URI" --profile paper --out "$reports" \
    --claims "$reports/claims.md" || echo "report: rc=$?"
}

for g in "${groups[@]}"; do
  case $g in
    1)
      sweep g1_cheap 'cell=split10_baseline,split10_distorted' 'seed=0,1,2'
      sweep g1_cheap1 'cell=split16_baseline,split10_augmented' seed=0
      sweep g1_learned 'cell=split10_learned_paper,split16_learned,split10_learned' seed=0
      sweep g1_seeds cell=split10_learned_paper 'seed=1,2'
      ;;
    2)
      sweep g2_mn10 'cell=modelnet10_baseline,modelnet10' 'data.fold=range(5)' seed=0
      ;;
    3)
      sweep g3_t3 'cell=split10_euclidean,split10_gc_cf,split10_gc' seed=0
      ;;
    4)
      sweep g4_mn40 'cell=modelnet40_baseline,modelnet40' 'data.fold=range(5)' seed=0
      ;;
    *) echo "unknown group $g (1-4)"; exit 2 ;;
  esac
  report
done
echo "=== $(date -u +%FT%TZ) paper runs: groups ${groups[*]} done"
