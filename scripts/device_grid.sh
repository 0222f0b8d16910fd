#!/usr/bin/env bash
# Run (or resume) one grid of scripts/grids.sh on a GPU machine in a chunk of bounded time, so that
# a grid longer than one device call runs as several calls: each call restores the run folders the
# last one brought back, trains until its time is up (SIGINT: the trainer checkpoints at the end of
# its current update and stops), then packs the run folders into $OUT for the next call.
#
# Here, once: bash scripts/device_prepare.sh   (wheels the device image lacks -> .device/wheels)
# Each call (the device tool, from the repo root, carrying .device; at most 600 s a call):
#   bash scripts/device_grid.sh GRID [SECONDS [OPTIONS...]]   # SECONDS of training, default 480;
#   OPTIONS go to `train compare` after the grid's own (a later option wins: --steps 200 for a check)
# PY (default python3) and DEVICE (default cuda) can be set to try the script on a CPU:
#   OUT=/tmp/out PY=.venv/bin/python DEVICE=cpu bash scripts/device_grid.sh cqlcore 60 --steps 300
# Then here, before the next call: bash scripts/device_grid.sh --keep GRID FILES_AT
#   (copies the call's returned parts into .device/runs/ for the next call to carry, and unpacks
#   them into runs/ so that `train compare --report-only` and scripts/collect_results.py read them)
# The grid is done when a call's log ends with the comparison written (every run finished).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--keep" ]; then
  g=$2; from=$3
  rm -rf ".device/runs/$g" && mkdir -p ".device/runs/$g"
  cp "$from"/"$g".tar.part* ".device/runs/$g/"
  cat ".device/runs/$g/$g".tar.part* | tar -xf -
  echo "kept $(du -sh ".device/runs/$g" | cut -f1) of $g's run folders; unpacked into runs/"
  exit 0
fi
g=${1:?usage: device_grid.sh GRID [SECONDS] | --keep GRID FILES_AT}
budget=${2:-480}
shift $(( $# > 1 ? 2 : 1 ))
PY=${PY:-python3}
: "${OUT:?OUT (the folder whose files the device tool brings back) is not set}"
# shellcheck source=scripts/grids.sh
source scripts/grids.sh
if [ -z "${SPEC[$g]:-}" ]; then
  echo "unknown grid '$g' (expected: ${!SPEC[*]})" >&2
  exit 2
fi
if [ "$PY" = python3 ]; then
  python3 -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .device/wheels/*.whl
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
if ls ".device/runs/$g/$g".tar.part* > /dev/null 2>&1; then
  cat ".device/runs/$g/$g".tar.part* | tar -xf -
  echo "restored $g's run folders from the last call"
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2> /dev/null || true
set +e
# shellcheck disable=SC2086
timeout --signal=INT --kill-after=60 "$budget" "$PY" -m train.cli compare "${SPEC[$g]}" \
  --policies "${POLICIES[$g]}" --seeds "${SEEDS[$g]}" --config "${CONF[$g]:-$CONFIG}" \
  --run-dir "${RUN_DIR[$g]}" --device "${DEVICE:-cuda}" --ensemble 64 --quiet ${EXTRA[$g]:-} "$@" 2>&1 | tee "$OUT/$g.log"
rc=${PIPESTATUS[0]}
set -e
case $rc in
  0) echo "$g: every run finished; comparison written" ;;
  124|130) echo "$g: chunk time up (rc $rc); the next call resumes from the checkpoints" ;;
  *) echo "$g: train compare failed (rc $rc)"; ;;
esac
# The run folders (configs, metrics, evaluations, checkpoints), in parts the tool brings back.
tar -cf - "${RUN_DIR[$g]}" | split -b 15m -d - "$OUT/$g.tar.part"
ls -la "$OUT"
exit $(( rc == 124 || rc == 130 ? 0 : rc ))
