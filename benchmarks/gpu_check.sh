#!/usr/bin/env bash
# The GPU check, for a device machine lent through the device tool (under 9 minutes, its output
# in $OUT/gpu_check.log): the CUDA-marked tests (tests/train/test_cuda.py), then the update
# throughput of the grid protocol's shape on CUDA against the same machine's CPU, each with the
# roofline line of benchmarks/bench_grid.py (GFLOP/s as a share of that device's measured
# torch.mm rate). Here, once: bash scripts/device_prepare.sh (the wheels the image lacks); then
# the call, carrying .device:  bash benchmarks/gpu_check.sh        (timeout_s 590)
set -uo pipefail
cd "$(dirname "$0")/.."
: "${OUT:?OUT (the folder whose files the device tool brings back) is not set}"
log="$OUT/gpu_check.log"
python3 -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .device/wheels/*.whl
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name())"
  echo "== CUDA-marked tests"
  timeout 200 python3 -m pytest -q -m cuda -p no:cacheprovider tests/train/test_cuda.py
  for device in cuda cpu; do
    echo "== update throughput, iql-grid shape (5 runs), $device"
    timeout 150 python3 benchmarks/bench_grid.py --shape iql-grid --runs 5 --rounds 1 --updates 30 \
      --device "$device" --threads "$(nproc)"
  done
} 2>&1 | tee "$log"
