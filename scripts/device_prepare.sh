#!/usr/bin/env bash
# Prepare, on this machine (it needs PyPI), what scripts/device_grid.sh needs on a GPU machine
# that reaches no network: the wheels its image lacks, for its Python 3.12, under .device/wheels/
# (ignored by git; the device tool carries it). The image already holds torch, numpy, pyarrow,
# h5py, pyyaml, typer, rich, scipy, matplotlib, tqdm, imageio, jinja2, cloudpickle, etils and
# absl-py. gymnasium-robotics is slimmed to what the maze and AntMaze environments load (its full
# wheel is 26 MB of hand and kitchen meshes, past what the tool carries beside this repo).
#
#   bash scripts/device_prepare.sh
set -euo pipefail
cd "$(dirname "$0")/.."
W=.device/wheels
rm -rf "$W" && mkdir -p "$W"
pins=$(.venv/bin/python -m pip freeze 2>/dev/null | grep -iE '^(pydantic|pydantic[-_]core|annotated[-_]types|typing[-_]inspection)==' || true)
echo "downloading wheels for Python 3.12 into $W"
python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 -d "$W" \
  mujoco==3.3.0 gymnasium==1.4.0 gymnasium-robotics==1.4.2 "minari==0.5.4" farama-notifications \
  pettingzoo glfw pyopengl ${pins:-pydantic pydantic-core annotated-types typing-inspection}
python3 - "$W" <<'PY'
import pathlib, sys, zipfile
# Drop the asset folders of the hand, Adroit and kitchen environments from gymnasium-robotics.
drop = ("adroit_hand/", "kitchen_franka/", "stls/", "hand/", "textures/")
for wheel in pathlib.Path(sys.argv[1]).glob("gymnasium_robotics-*.whl"):
    slim = wheel.with_suffix(".slim")
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(slim, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            name = item.filename
            if any(f"envs/assets/{d}" in name for d in drop):
                continue
            data = src.read(item)
            if name.endswith(".dist-info/RECORD"):
                data = b"\n".join(line for line in data.split(b"\n")
                                  if not any(f"envs/assets/{d}".encode() in line for d in drop))
            dst.writestr(item, data)
    slim.replace(wheel)
PY
du -sh "$W"
