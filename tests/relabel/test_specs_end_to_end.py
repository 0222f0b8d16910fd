"""The shipped AntMaze specs build end to end on antmaze-shaped data passed by path, and the
real dataset without --download fails with one line saying how to get it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from typer.testing import CliRunner

from relabel import api
from relabel.cli import app
from relabel.sources.generate import ensure_dataset
from relabel.spec import load_spec

SPECS = Path(__file__).parents[2] / "specs"


@pytest.mark.parametrize(("name", "maze"), [("antmaze_medium.yaml", "medium"), ("antmaze_large.yaml", "large")])
def test_antmaze_spec_builds_on_shaped_data(tmp_path, name, maze):
    data = ensure_dataset("antmaze-shaped", {"maze": maze, "transitions": 3000, "seed": 0},
                          tmp_path / "cache", progress=False)
    spec = yaml.safe_load((SPECS / name).read_text())
    spec["source"] = {"kind": "minari", "path": str(data)}
    spec["split"]["n_chunks"] = 30
    spec["output"] = {"dir": str(tmp_path / "out"), "formats": ["parquet", "hdf5"]}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(spec))
    manifest = api.build_file(path)
    assert manifest["obs_dim"] == 29 and manifest["act_dim"] == 8
    n_tasks = len(load_spec(path).tasks)
    assert len(manifest["tasks"]) == n_tasks
    for policy in ("none", "uds", "cuds"):
        rows = sum(s["rows_own"] for s in manifest["policies"][policy]["tasks"].values())
        assert rows == manifest["source_rows"]
    t = pq.read_table(tmp_path / "out" / "uds" / f"{manifest['tasks'][0]}.parquet")
    obs = np.stack(t.column("obs").to_numpy(zero_copy_only=False))
    # D4RL's 29 dims: the 27-dim state, then x, y (= achieved_goal, the position after reset).
    assert obs.shape[1] == 29


def test_real_antmaze_without_download_is_one_line(tmp_path):
    result = CliRunner().invoke(app, ["build", str(SPECS / "antmaze_medium.yaml"), "--quiet",
                                      "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1
    assert "D4RL/antmaze/medium-play-v1" in lines[0] and "--download" in lines[0]
    assert "specs/antmaze_medium_shaped.yaml" in lines[0]  # how to try the path offline


def test_antmaze_offline_standin_builds_trains_and_evaluates_in_the_real_env(tmp_path):
    from train.config import make_config
    from train.loop import fit

    spec = yaml.safe_load((SPECS / "antmaze_medium_shaped.yaml").read_text())
    spec["source"]["params"]["transitions"] = 3000  # the shipped spec's data, smaller
    spec["split"]["n_chunks"] = 15
    spec["output"]["dir"] = str(tmp_path / "out")
    spec["evaluation"]["episodes"] = 1
    path = tmp_path / "shaped.yaml"
    path.write_text(yaml.safe_dump(spec))
    manifest = api.build_file(path)
    assert manifest["spec"]["name"].endswith("shaped-test-data")  # stand-in data says so
    cfg = make_config("cpu", algorithm="iql", actor_hidden=(16,), critic_hidden=(16,), batch_per_task=8,
                      steps=100, log_every=50, eval_every=0, eval_episodes=1, checkpoint_every=100,
                      precision="fp32")
    fit(tmp_path / "out", "uds", cfg, tmp_path / "run", progress=False)
    evaluation = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert evaluation["step"] == 100 and set(evaluation["success"]) == set(manifest["tasks"])
    assert evaluation["episodes"] == 1
