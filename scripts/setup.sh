#!/usr/bin/env bash
# Create .venv (if needed) and install the project with its dev extras and the CPU torch 2.13.0.
# Users with a GPU: install your CUDA build of torch first; pip keeps it (the project needs >=2.3).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
. .venv/bin/activate
if python -c "import torch" 2>/dev/null; then
  pip install -q -e ".[dev]"
else
  pip install -q torch==2.13.0 -e ".[dev]"
fi
