#!/usr/bin/env bash
# Creates .venv and installs lilmaps-cli into it (with the test tools).
# On a machine without an NVIDIA GPU it installs the CPU build of PyTorch first
# (torch==2.13.0, which pip finds as a local CPU wheel on the project's machines);
# with a GPU, torch comes as an ordinary dependency (its CUDA build).
# Override with LILMAPS_TORCH="torch==X.Y" (or LILMAPS_TORCH=skip).
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
PIP=".venv/bin/python -m pip"
export PIP_DISABLE_PIP_VERSION_CHECK=1
TORCH_SPEC=${LILMAPS_TORCH:-}
if [ -z "$TORCH_SPEC" ]; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    TORCH_SPEC=skip
  else
    TORCH_SPEC="torch==2.13.0"
  fi
fi
if [ "$TORCH_SPEC" != skip ] && ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing $TORCH_SPEC" >&2
  $PIP install -q "$TORCH_SPEC"
fi
echo "setup: installing lilmaps-cli and its dependencies into .venv" >&2
$PIP install -q -e ".[dev]"
echo "setup: done (.venv/bin/lilmaps)" >&2
