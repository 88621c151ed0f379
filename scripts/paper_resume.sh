#!/usr/bin/env bash
# Resume the paper-size campaign (issue 18) on this machine, new or not, from the run archive in
# this checkout (reports/paper_store: the store's runs and the unfinished cells' checkpoints).
#
#   GWCNN_DATA=../shared/data bash scripts/paper_resume.sh
#
# 1. The lanes run from a clone at a fixed commit, so edits here cannot change a running job:
#    $CLONE (default ../paper) is cloned from this checkout's HEAD, or moved to it when it
#    exists, and set up (scripts/setup.sh).
# 2. scripts/paper_runs.sh starts there in the background (nohup), with its store, lane logs
#    and reports under $RUNS (default ../runs/paper), the caches under $CACHE (default
#    ../cache), and ARCHIVE = this checkout's reports/paper_store: it first imports the runs its
#    store lacks and writes their checkpoints back, then exports into the archive every
#    10 minutes. Commit reports/paper_store before the session ends (its checkpoints once a
#    session: 6-8 MB per learned cell each time).
#
# It refuses to start while a paper_runs.sh runs. To stop the lanes, each job checkpointing where
# it is, and export the archive (scripts/paper_stop.sh; --at HH:MM to stop before a session's
# end, which comes without warning):
#   bash scripts/paper_stop.sh
# Env: CLONE, RUNS, CACHE, GWCNN_DATA, PLAN (passed on).
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/paper_env.sh  # here, clone, runs, cache
data="$(realpath -m "${GWCNN_DATA:-../shared/data}")"
if pgrep -f "scripts/paper_runs.sh" > /dev/null; then
  echo "paper_resume: a paper_runs.sh runs already (pgrep -f scripts/paper_runs.sh); stop it first"
  exit 1
fi
commit="$(git rev-parse HEAD)"
if [ -d "$clone/.git" ]; then
  git -C "$clone" fetch -q "$here" "$commit"
  git -C "$clone" checkout -q "$commit"
else
  git clone -q "$here" "$clone"
  git -C "$clone" checkout -q "$commit"
fi
bash "$clone/scripts/setup.sh"
mkdir -p "$runs" "$cache"
echo "paper_resume: lanes from $clone at ${commit:0:7}; store $runs/mlflow.db, logs $runs/run.log" \
  "and $runs/lane1.log, archive $here/reports/paper_store"
cd "$clone"
PYTHONPATH="$clone" GWCNN_DATA="$data" GWCNN_CACHE="$cache" STORE="$runs/mlflow.db" \
  REPORTS="$runs/reports" ARCHIVE="$here/reports/paper_store" \
  nohup bash scripts/paper_runs.sh >> "$runs/run.log" 2>&1 &
echo "paper_resume: started (pid $!)"
