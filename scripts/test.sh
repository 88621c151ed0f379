#!/usr/bin/env bash
# Set up the environment and run lint + the full test suite (what CI runs).
# The suite runs on PYTEST_WORKERS pytest-xdist workers (default: a worker a core, at most 4);
# each worker's torch takes one thread (tests/conftest.py). Most of the suite's time is jobs
# it starts and waits for (sweeps, kills and resumes, servers), so two workers on 2 cores took
# 30.5 min where one took 43 (both beside two campaign jobs). PYTEST_WORKERS=0: one process.
# Extra arguments go to pytest (a file, -k EXPR).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
ruff check .
workers="${PYTEST_WORKERS:-$(( $(nproc) < 4 ? $(nproc) : 4 ))}"
if [ "$workers" -gt 0 ]; then
  pytest -q -n "$workers" --dist worksteal --durations=15 "$@"
else
  pytest -q --durations=15 "$@"
fi
