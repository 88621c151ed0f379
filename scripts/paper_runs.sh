#!/usr/bin/env bash
# Issue 18: Tables 1-4 at profile=paper, in the order of the plan (scripts/paper_plan.yaml),
# resumable across sessions.
#
#   GWCNN_DATA=../shared/data bash scripts/paper_runs.sh            # all groups, in order
#   GWCNN_DATA=../shared/data bash scripts/paper_runs.sh 1 3        # only groups 1 and 3
#
# Rerunning the same command skips every cell x seed (x fold) already FINISHED, and a run that was
# killed (SIGTERM / SIGKILL / a session's end) goes on in the same MLflow run from its last
# epoch checkpoint. Run it from a clone at a fixed commit, so edits cannot change a running job:
#   git clone . ../paper && cd ../paper && bash scripts/setup.sh
#   STORE=/abs/path/mlflow.db GWCNN_CACHE=/abs/cache nohup bash scripts/paper_runs.sh &
#
# Lanes: the plan's `parallel` (or $LANES) copies of this script go through the same sweeps in
# the same order, each one job at a time (hydra.launcher.n_jobs=1). A job that another lane is
# running is skipped at once (its claim in the store), so the lanes work as one queue: a lane
# that ends a job starts the next one nobody runs, and no core idles at the end of a sweep or a
# group. Lane k logs to $LOGS/lane<k>.log (default: beside the store).
# Lane 0 writes the tables and the claims to $REPORTS (default reports/; the fast profile's are
# in reports/fast/) after each group, and the campaign's progress page
# ($REPORTS/paper_progress.md), then once more when every lane is done.
#
# Archive: the machine is not kept between sessions (a new session may find no store, no cache
# and no checkpoint), so the campaign's state lives in the repository, in $ARCHIVE (default
# reports/<profile>_store; gwcnn_repro/tracking/archive.py). At the start, the archive's runs
# that the store lacks are imported into it and their checkpoints written back under
# $GWCNN_CACHE/checkpoints (so a cell stopped on another machine resumes here); while the lanes
# run, the store and the checkpoints are exported into it every $ARCHIVE_EVERY_S seconds
# (default 600) and once more at the end. Commit $ARCHIVE before the session ends: the run
# records (a few hundred KB) as often as you like, the checkpoints (6-8 MB per learned cell,
# rewritten each epoch) once a session, at its end, to keep the repository's history small.
#
# Env: PLAN (default scripts/paper_plan.yaml), STORE, REPORTS, LOGS, LANES, ARCHIVE,
# ARCHIVE_EVERY_S, GWCNN_CACHE (default .cache/gwcnn, as conf/paths).
set -uo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
export GWCNN_DATA="${GWCNN_DATA:-../shared/data}"
plan="${PLAN:-scripts/paper_plan.yaml}"
progress() { python -m gwcnn_repro.report.progress --plan "$plan" "$@"; }
profile="$(progress profile)" || exit 2
store="${STORE:-$PWD/outputs/$profile/mlflow.db}"
mkdir -p "$(dirname "$store")"
export MLFLOW_TRACKING_URI="sqlite:///$store"
reports="${REPORTS:-reports}"
sweeps="$(dirname "$store")/sweeps"
logs="${LOGS:-$(dirname "$store")}"
groups=("$@")
if [ ${#groups[@]} -eq 0 ]; then
  all="$(progress groups)" || exit 2
  read -r -a groups <<< "$all"
fi
lanes="${LANES:-$(progress parallel)}" || exit 2
archive="${ARCHIVE:-reports/${profile}_store}"
checkpoints="${GWCNN_CACHE:-.cache/gwcnn}/checkpoints"

archive_export() {
  gwcnn-store export --tracking-uri "$MLFLOW_TRACKING_URI" --checkpoints "$checkpoints" \
    --out "$archive" 2>&1 | grep -v "Downloading artifacts" || echo "archive export: rc=$?"
}
if [ -d "$archive/runs" ]; then
  gwcnn-store import "$archive" --tracking-uri "$MLFLOW_TRACKING_URI" \
    --checkpoints "$checkpoints" || { echo "archive import failed: $archive"; exit 2; }
fi
# the exporter's sleep is killed with it (an orphaned sleep would hold this script's stdout open)
( trap 'kill "$nap" 2>/dev/null; exit 0' TERM
  while :; do sleep "${ARCHIVE_EVERY_S:-600}" & nap=$!; wait "$nap"; archive_export; done ) &
exporter=$!
trap 'kill "$exporter" 2>/dev/null' EXIT

report() {
  gwcnn-report --tracking-uri "$MLFLOW_TRACKING_URI" --profile "$profile" --out "$reports" \
    --claims "$reports/claims.md" --progress "$reports/${profile}_progress.md" --plan "$plan" \
    || echo "report: rc=$?"
}

lane() {  # k: every sweep of the groups, in order, one job at a time
  local k=$1 g name
  for g in "${groups[@]}"; do
    while IFS=$'\t' read -r -a line; do
      name=${line[1]}
      echo "=== $(date -u +%FT%TZ) lane $k, group $g, sweep $name: ${line[*]:2}"
      gwcnn-run -m "profile=$profile" "${line[@]:2}" hydra.launcher.n_jobs=1 \
        "hydra.sweep.dir=$sweeps/$name/lane$k" || echo "sweep $name: rc=$?"
    done < <(progress sweeps "$g")
    [ "$k" = 0 ] && report
  done
  echo "=== $(date -u +%FT%TZ) lane $k: groups ${groups[*]} done"
}

pids=()
for ((k = 1; k < lanes; k++)); do
  lane "$k" >> "$logs/lane$k.log" 2>&1 &
  pids+=($!)
  sleep 2  # the lanes start apart (were their first claims to race, one would still win)
done
lane 0
for p in "${pids[@]}"; do wait "$p"; done
kill "$exporter" 2>/dev/null
archive_export
report
echo "=== $(date -u +%FT%TZ) paper runs: groups ${groups[*]} done"
