#!/usr/bin/env bash
# Set up a virtual environment (CPU torch 2.13.0) and run lint + the full test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
. .venv/bin/activate
pip install -q torch==2.13.0 -e ".[dev]"
ruff check .
pytest -q
