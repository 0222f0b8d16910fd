#!/usr/bin/env bash
# Make (or reuse) .venv with the project and its dev tools. torch goes first, pinned, so that
# nothing later pulls a multi-GB CUDA build; pass TORCH_SPEC to choose another build. Each step
# says what it installs, and pip lists what it collects (a first run takes a few minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH=${TORCH_SPEC:-torch==2.13.0}
say() { echo "setup: $*"; }
if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $("$PY" --version 2>&1)"
  "$PY" -m venv .venv
fi
say "upgrading pip"
.venv/bin/python -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
say "installing $TORCH first (the CPU build where one is available), so no CUDA build is pulled later"
.venv/bin/python -m pip install --progress-bar off "$TORCH"
say "installing the project (-e .[dev]: its dependencies, then the dev tools pytest, ruff, mypy, pandas, polars, ...)"
.venv/bin/python -m pip install --progress-bar off -e ".[dev]"
.venv/bin/python -c "import relabel, torch; print('setup: done: relabel', relabel.__version__, '| torch', torch.__version__)"
