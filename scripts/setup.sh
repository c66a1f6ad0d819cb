#!/usr/bin/env bash
# Sets up .venv with the CPU build of torch and the project (editable) with every extra: the service
# (server: web layer + science), the bedside/stream clients, report figures, simulated patients and
# the load test, and the dev tools (pyproject.toml says what each extra holds).
# Idempotent: a second run only checks. torch is pinned and installed first because an unpinned
# torch makes pip download a CUDA build of several GB.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
  .venv/bin/python -m pip install --quiet --upgrade pip
fi
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".[server,clients,reports,loadtest,dev]"
.venv/bin/python -c "import torch, models; print(f'setup ok: torch {torch.__version__}')"
