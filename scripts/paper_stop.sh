#!/usr/bin/env bash
# Stop the paper-size campaign's lanes (scripts/paper_runs.sh, as scripts/paper_resume.sh starts
# them) without losing work, then export the run archive, ready to commit:
#
#   bash scripts/paper_stop.sh                    # now
#   nohup bash scripts/paper_stop.sh --at 22:40 > ../runs/paper/stop.log 2>&1 &   # at 22:40
#
# 1. The lanes' scripts (and their archive exporter) end first, so no lane starts another job.
# 2. Each running job gets SIGTERM: it saves its state at its next safe point (a Siamese step,
#    a classifier batch; a cold map needs none: its Γ are cached), ends its MLflow run KILLED
#    and exits. Waits up to WAIT_S seconds (default 600) for them; one still running then is
#    left alone (exit 1).
# 3. The store and the stopped jobs' checkpoints are exported into the archive
#    (reports/paper_store), so the next session resumes each job where it stopped
#    (scripts/paper_resume.sh). Commit the archive after it.
#
# A session ends without warning and a SIGKILL saves nothing: a job then loses what it did
# since its last save (resources.checkpoint_within_epoch_s, 10 min, inside a Siamese epoch).
# Stopping a few minutes before the end loses nothing.
#
# --at HH:MM is the next such time: today, or tomorrow when it has passed today (a session may
# cross midnight); the time it will stop at is printed first. A full date-time (--at
# '2026-12-25 02:05') that has passed is refused. The whole script is read before it waits, so
# editing this file (a git pull, a branch switch) while it waits changes nothing.
#
# Only the processes of the lanes' clone are stopped: scripts whose working folder is $CLONE,
# jobs run from $CLONE/.venv/bin/gwcnn-run (another checkout's tests and lanes go on).
# Env: CLONE (default ../paper), RUNS (../runs/paper), CACHE (../cache), ARCHIVE
# (reports/paper_store of this checkout), WAIT_S.
set -uo pipefail
main() {  # the whole body, parsed before anything runs (see above)
cd "$(dirname "$0")/.."
. scripts/paper_env.sh  # here, clone, runs, cache
archive="$(realpath -m "${ARCHIVE:-reports/paper_store}")"
wait_s="${WAIT_S:-600}"
say() { echo "paper_stop: $(date -u +%T) UTC: $*"; }

case "${1:-}" in
  "") ;;
  --at)
    if [ $# -ne 2 ]; then echo "usage: paper_stop.sh [--at HH:MM]" >&2; exit 2; fi
    if ! target="$(date -d "$2" +%s 2> /dev/null)"; then
      echo "paper_stop: --at '$2' is not a time of day (HH:MM, as date -d reads it)" >&2
      exit 2
    fi
    now="$(date +%s)"
    if [ "$target" -le "$now" ] && [[ "$2" =~ ^[0-9]{1,2}:[0-9]{2}(:[0-9]{2})?$ ]]; then
      target="$(date -d "tomorrow $2" +%s)"  # a time of day already past today: tomorrow's
    fi
    if [ "$target" -le "$now" ]; then
      echo "paper_stop: --at '$2' ($(date -d "@$target" '+%F %T')) is past; stop now without --at" >&2
      exit 2
    fi
    say "will stop the lanes of $clone at $(date -d "@$target" '+%F %T %Z')"
    sleep $((target - now))
    ;;
  *) echo "usage: paper_stop.sh [--at HH:MM]" >&2; exit 2 ;;
esac

lane_pids() {  # the lanes' bash processes (and their exporter subshells)
  local p
  for p in $(pgrep -f "scripts/paper_runs.sh"); do
    [ "$(readlink "/proc/$p/cwd" 2> /dev/null)" = "$clone" ] && echo "$p"
  done
}
job_pids() { pgrep -f "^[^ ]*python[^ ]* $clone/.venv/bin/gwcnn-run( |$)"; }

lanes="$(lane_pids | xargs)"
if [ -n "$lanes" ]; then
  # the exporter's sleep ends with it (its TERM trap); the lanes' running job is left running
  kill -TERM $lanes 2> /dev/null
  say "lanes ended (pids $lanes): no lane starts another job"
else
  say "no lane of $clone runs"
fi
jobs="$(job_pids | xargs)"
if [ -n "$jobs" ]; then
  kill -TERM $jobs 2> /dev/null
  say "SIGTERM to the running jobs (pids $jobs): each saves its state at its next safe point"
  waited=0
  while [ -n "$(job_pids)" ] && [ "$waited" -lt "$wait_s" ]; do
    sleep 2
    waited=$((waited + 2))
  done
  left="$(job_pids | xargs)"
  if [ -n "$left" ]; then
    say "jobs $left still run after ${wait_s} s; left alone (stop them by hand, or wait)"
    exit 1
  fi
  say "every job stopped, after ${waited} s"
else
  say "no job of $clone runs"
fi

store="$runs/mlflow.db"
if [ ! -f "$store" ]; then
  say "no store at $store: nothing to export"
  exit 0
fi
gwcnn_store="$here/.venv/bin/gwcnn-store"
[ -x "$gwcnn_store" ] || gwcnn_store="$clone/.venv/bin/gwcnn-store"
"$gwcnn_store" export --tracking-uri "sqlite:///$store" --checkpoints "$cache/checkpoints" \
  --out "$archive" 2>&1 | grep -v "Downloading artifacts"
rc=${PIPESTATUS[0]}
if [ "$rc" -ne 0 ]; then
  say "archive export failed (rc $rc)"
  exit "$rc"
fi
say "archive exported to $archive: commit it; resume with scripts/paper_resume.sh"
}
main "$@"
exit $?
