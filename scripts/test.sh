#!/usr/bin/env bash
# Set up the environment and run lint + the full test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
ruff check .
pytest -q
