"""The reward predictor: a per-task classifier labels the shared rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relabel import api
from relabel.classifier import auc, load_classifier
from relabel.learned import RewardPredictor, row_features
from relabel.policies import Context
from relabel.spec import load_spec
from tests.relabel.conftest import plan_task, point_spec

FAST = {"hidden": [32, 32], "steps": 300, "batch_size": 64}


def goal_context(seed: int = 0, n: int = 3000) -> Context:
    """2-D points; task t succeeds within 0.5 of its goal; tasks own a third of the rows each."""
    rng = np.random.default_rng(seed)
    goals = np.array([[1.0, 1.0], [-1.0, 1.0], [0.0, -1.0]], np.float32)
    next_obs = rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    oracle = (np.linalg.norm(next_obs[:, None] - goals[None], axis=-1) < 0.5).astype(np.float32)
    tasks = rng.integers(0, 3, n).astype(np.int16)
    rewards = oracle[np.arange(n), tasks]
    obs = (next_obs - rng.normal(0, 0.1, (n, 2))).astype(np.float32)
    return Context(tasks, rewards, rewards > 0, oracle, True, np.zeros(3, np.float32),
                   obs=obs, actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32), next_obs=next_obs)


def test_auc_of_a_reference_case():
    assert auc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0
    assert auc(np.array([1.0]), np.array([1.0])) == 0.5
    assert auc(np.array([1.0, 3.0]), np.array([2.0])) == 0.5


@pytest.mark.parametrize("features", ["next_obs", "transition"])
def test_predictor_separates_held_out_successes(features):
    ctx = goal_context()
    params = RewardPredictor(kind="reward_predictor", features=features, **FAST)
    for task in range(3):
        plan = plan_task("reward_predictor", ctx, task, params)
        shared = plan.shared
        truth = ctx.oracle[plan.rows[shared], task] > 0  # shared rows: never seen in training
        assert 20 < truth.sum() < shared.sum() - 20
        assert auc(plan.rewards[shared][truth], plan.rewards[shared][~truth]) > 0.9
        own = ~shared
        assert np.array_equal(plan.rewards[own], ctx.rewards[plan.rows[own]])
        assert ((plan.rewards >= 0) & (plan.rewards <= 1)).all()


def test_predictor_is_deterministic_and_thresholds():
    ctx = goal_context(1)
    params = RewardPredictor(kind="reward_predictor", **FAST)
    a, b = plan_task("reward_predictor", ctx, 0, params), plan_task("reward_predictor", ctx, 0, params)
    assert np.array_equal(a.rewards, b.rewards)
    cut = plan_task("reward_predictor", ctx, 0, params.model_copy(update={"threshold": 0.5}))
    assert set(np.unique(cut.rewards[cut.shared])) <= {0.0, 1.0}
    assert np.array_equal(cut.rewards[cut.shared], (a.rewards[a.shared] >= 0.5).astype(np.float32))
    assert np.array_equal(cut.terminals[cut.shared], a.rewards[a.shared] >= 0.5)
    other_seed = plan_task("reward_predictor", ctx, 0, params.model_copy(update={"seed": 1}))
    assert not np.array_equal(other_seed.rewards, a.rewards)


def test_build_saves_classifiers_that_reproduce_the_labels(tmp_path, point_source):
    import pyarrow.parquet as pq

    sharing = [{"kind": "uds"}, {"kind": "reward_predictor", **FAST}]
    path = point_spec(tmp_path, point_source, sharing=sharing, output={"dir": str(tmp_path / "out")},
                      reward={"kind": "goal_reached", "radius": 0.8, "terminate_on_success": True})
    manifest = api.build_file(path)
    out = tmp_path / "out"
    prep = api.prepare(load_spec(path))
    entry = manifest["policies"]["reward_predictor"]
    assert entry["facts"]["needs_model"] and entry["facts"]["name"] == "Reward Predictor"
    for name in manifest["tasks"]:
        rel = entry["files"]["classifiers"][name]
        assert rel in manifest["file_identity"]
        model = load_classifier(out / rel)
        assert json.loads((out / rel).with_suffix(".json").read_text())["features"] == "next_obs"
        t = pq.read_table(out / "reward_predictor" / f"{name}.parquet", columns=["reward", "shared", "row"])
        shared, rows = t.column("shared").to_numpy(), t.column("row").to_numpy()
        again = model.predict(row_features(prep.context, rows[shared], "next_obs"))
        assert np.allclose(t.column("reward").to_numpy()[shared], again, atol=1e-6)
        stats = entry["tasks"][name]
        assert 0 <= stats["predicted_precision"] <= 1 and 0 <= stats["predicted_recall"] <= 1
        assert stats["predicted_auc"] > 0.7


def test_inspect_reports_precision_and_recall(tmp_path, point_source):
    from typer.testing import CliRunner

    from relabel.cli import app

    path = point_spec(tmp_path, point_source, sharing=[{"kind": "reward_predictor", **FAST}],
                      output={"dir": str(tmp_path / "out")})
    manifest = api.build_file(path)
    result = CliRunner().invoke(app, ["inspect", str(tmp_path / "out")], env={"COLUMNS": "120"})
    assert result.exit_code == 0, result.output
    assert "precision" in result.output and "recall" in result.output
    s = manifest["policies"]["reward_predictor"]["tasks"]["g0"]
    assert f"{100 * s['predicted_recall']:.1f}%" in result.output
