#!/usr/bin/env bash
# Set up the environment and run the main job: the paper's §3.1 toy experiment on real SHREC'11
# meshes (geometry pipeline -> GW layer -> implicit gradient -> learned D0), writing
# reports/toy_metric_learning.{md,png}. Extra arguments go to the script.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
python scripts/toy_metric_learning.py "$@"
