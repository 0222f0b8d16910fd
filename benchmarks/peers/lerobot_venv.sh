#!/usr/bin/env bash
# Make (or reuse) the venv of the LeRobot peer check: the real `lerobot` package in a virtualenv
# of its own. Prints the venv's python as an absolute path. $LEROBOT_VENV chooses the folder
# (default .venv-lerobot in the repository). Used by benchmarks/peers/peer_lerobot.py; never by
# CI. Needs PyPI once (a few GB: see torch below).
#
# - lerobot 0.4.4 is the newest release for Python 3.11. It pins torch < 2.11 and brings robot
#   drivers, wandb and rerun; a dataset reader needs none of them, so it goes in with --no-deps,
#   then only what `lerobot.datasets.lerobot_dataset` imports.
# - torch: that module imports torchvision, and PyPI's torchvision wheels link against CUDA
#   torch (libtorch_cuda.so): with the CPU-only torch==2.13.0 the project pins they fail to
#   load ("operator torchvision::nms does not exist"). So this venv takes a CUDA torch and the
#   torchvision built for it, named together so that pip picks the pair (default: the release
#   pair this machine keeps on disk; the nvidia runtime wheels come from PyPI). It runs on CPU.
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${LEROBOT_VENV:-$PWD/.venv-lerobot}
LEROBOT=${LEROBOT_SPEC:-lerobot==0.4.4}
read -r -a TORCH <<< "${LEROBOT_TORCH_SPEC:-torch==2.14.1 torchvision==0.29.1}"
say() { echo "lerobot_venv: $*" >&2; }
if [ ! -x "$VENV/bin/python" ]; then
  say "creating $VENV"
  "${PYTHON:-python3}" -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset" 2>/dev/null; then
  say "installing ${TORCH[*]} (CUDA builds with their nvidia runtime wheels: a few GB, once)"
  "$VENV/bin/python" -m pip install --quiet "${TORCH[@]}" >&2
  say "installing $LEROBOT (no dependencies)"
  "$VENV/bin/python" -m pip install --quiet --no-deps "$LEROBOT" >&2
  say "installing what its dataset reader imports: datasets, huggingface-hub, av, accelerate, ..."
  "$VENV/bin/python" -m pip install --quiet "${TORCH[@]}" "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" \
    "av>=15,<16" accelerate pandas pillow packaging jsonlines einops draccus==0.10.0 termcolor deepdiff \
    "gymnasium>=1.1.1,<2" >&2
  "$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset" >&2
fi
echo "$(cd "$VENV" && pwd)/bin/python"
