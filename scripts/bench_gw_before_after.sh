#!/usr/bin/env bash
# The GW layer benchmark, every form of the metrics against POT in one run on one machine:
# `gwcnn-bench gw` times dense, factored D and factored D and D0 (issue 16) beside POT's
# numpy and torch solvers, and writes reports/gw_benchmark.md (or $REPORT).
#   bash scripts/bench_gw_before_after.sh [extra gwcnn-bench gw args, e.g. --d-rank auto]
#
# It used to run `gwcnn-bench gw` at a base commit (16d1653, before issue 6) and at HEAD back to
# back. That comparison is obsolete: it is recorded at commit c450230 (reports/gw_benchmark.md
# there), the base's benchmark takes other options (--iters, no --d-rank / --d0-rank /
# --cold-iters / --warm-iters), HEAD's benchmark is a package without `python -m` (it is the
# `gwcnn-bench` entry point), and the before/after of issue 16 (dense against factored) is now
# rows of one run. To time an old commit, run its own benchmark in a worktree of it.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ $# -gt 0 && "$1" != -* ]]; then
  echo "bench_gw_before_after.sh: a base commit ($1) is no longer taken: the forms (dense," \
    "factored D, factored D and D0) and POT are rows of one run; pass gwcnn-bench gw options" \
    "only (see: gwcnn-bench gw --help)" >&2
  exit 2
fi
bench="${GWCNN_BENCH:-.venv/bin/gwcnn-bench}"
# defaults first: an option given again in "$@" wins (argparse keeps the last)
exec "$bench" gw --repeats 5 --pot-repeats 2 --report "${REPORT:-reports/gw_benchmark.md}" "$@"
