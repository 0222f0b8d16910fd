"""The CUDS loop end to end: relabel build -> train fit with periodic rescoring by relabel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from relabel import api
from relabel.rounds import commit_round, read_rounds
from tests.relabel.conftest import point_spec, write_point_minari
from train.config import make_config
from train.loop import fit, read_metrics, relabel_rescore_hook


def build_cuds(tmp_path: Path, monkeypatch) -> tuple[Path, Path]:
    """A tiny cuds build; returns (build folder, run folder)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari-root"))
    src = write_point_minari(tmp_path / "src", "point-random-v0")
    spec = point_spec(tmp_path, {"kind": "minari", "path": str(src)}, sharing=[
        {"kind": "cuds", "percentile": 50}])
    api.build_file(spec)
    return tmp_path / "out", tmp_path / "run"


def tiny_config(**changes):
    base = dict(steps=40, batch_per_task=16, actor_hidden=(16, 16), critic_hidden=(16, 16),
                n_sampled_actions=2, log_every=10, eval_every=0, eval_episodes=0,
                checkpoint_every=20, rescore_every=15)
    return make_config("cpu", **{"precision": "fp32", **base, **changes})


@pytest.mark.parametrize("algorithm", ["cql", "iql", "td3bc"])
def test_cuds_loop_two_rounds_weights_change(tmp_path, monkeypatch, algorithm):
    out, run = build_cuds(tmp_path, monkeypatch)
    cfg = tiny_config(algorithm=algorithm)
    fit(out, "cuds", cfg, run, progress=False, rescore_hook=relabel_rescore_hook(out, "cuds", run))
    records = read_rounds(out, "cuds", run / "rounds")
    assert [r["round"] for r in records] == [1, 2]
    assert [r["steps"] for r in records] == [15, 15]
    events = [r for r in read_metrics(run / "metrics.jsonl") if r.get("event") == "rescore"]
    assert [e["round"] for e in events] == [1, 2]
    for task in api.read_manifest(out)["tasks"]:
        w1 = pq.read_table(run / "rounds" / "1" / f"{task}.parquet").column("weight").to_numpy()
        w2 = pq.read_table(run / "rounds" / "2" / f"{task}.parquet").column("weight").to_numpy()
        shared = pq.read_table(out / "cuds" / f"{task}.parquet", columns=["shared"]).column(0).to_numpy()
        assert ((w1 >= 0) & (w1 <= 1)).all() and (w1[~shared] == 1).all()
        assert not np.allclose(w1[shared], w2[shared])
    assert not (out / "cuds" / "rounds").exists()  # the build itself is untouched
    assert json.loads((run / "critic" / "critic.json").read_text())["algorithm"] == algorithm


def test_resumed_cuds_run_advances_tau_by_the_updates_since_the_last_round(tmp_path, monkeypatch):
    """A run stopped after round 2 and resumed counts the steps from round 2's critic, not from 0.

    Rounds come every 10 updates except at a run's last step (the run ends there), so the
    resumed run's first round, at 40, follows round 2 at 20 by 20 updates."""
    out, run = build_cuds(tmp_path, monkeypatch)
    cfg = tiny_config(steps=30, checkpoint_every=10, rescore_every=10)
    fit(out, "cuds", cfg, run, progress=False, rescore_hook=relabel_rescore_hook(out, "cuds", run))
    fit(out, "cuds", cfg.replace(steps=50), run, resume=True, progress=False,
        rescore_hook=relabel_rescore_hook(out, "cuds", run))
    records = read_rounds(out, "cuds", run / "rounds")
    assert [r["critic_step"] for r in records] == [10, 20, 40]
    assert [r["steps"] for r in records] == [10, 10, 20]


@pytest.mark.parametrize(("value", "match"), [(float("nan"), "not finite"), (5.0, r"outside \[0, 1\]"),
                                              (-1.0, r"outside \[0, 1\]")])
def test_a_damaged_round_file_is_refused_not_trained_on(tmp_path, monkeypatch, value, match):
    import pyarrow as pa

    from train.data import DataError, load_dataset

    out, run = build_cuds(tmp_path, monkeypatch)
    fit(out, "cuds", tiny_config(steps=20), run, progress=False, rescore_hook=relabel_rescore_hook(out, "cuds", run))
    task = api.read_manifest(out)["tasks"][0]
    path = run / "rounds" / "1" / f"{task}.parquet"
    table = pq.read_table(path)
    weights = table.column("weight").to_numpy().copy()
    weights[len(weights) // 2] = value
    pq.write_table(table.set_column(table.schema.get_field_index("weight"), "weight", pa.array(weights)), path)
    with pytest.raises(DataError, match="the file was changed|sha256 mismatch"):  # not what its record says
        load_dataset(out, "cuds", round=1, rounds_root=run / "rounds")
    commit_round(out, api.read_manifest(out), "cuds", read_rounds(out, "cuds", run / "rounds")[0], run / "rounds")
    with pytest.raises(DataError, match=match):  # recorded so by a faulty writer: the values are checked too
        load_dataset(out, "cuds", round=1, rounds_root=run / "rounds")
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.raises(DataError, match="the file was changed"):
        load_dataset(out, "cuds", round=1, rounds_root=run / "rounds")
