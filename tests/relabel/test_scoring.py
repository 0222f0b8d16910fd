"""CUDS/CDS rescoring with synthetic critic artifacts (no trainer needed)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from relabel import api
from relabel.errors import OutputError
from relabel.policies import ShareCUDS
from relabel.rounds import read_round_weights
from relabel.scoring import TauState, conservative_weights, load_critic, sigmoid, weight_summary
from tests.relabel.conftest import GOALS, point_spec


class GoalCritic(torch.nn.Module):
    """Q = -scale * distance of the position to the task's goal: high near the goal."""

    def __init__(self, goals: list[list[float]], scale: float):
        super().__init__()
        self.goals = torch.tensor(goals, dtype=torch.float32)
        self.scale = scale

    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return -self.scale * torch.linalg.norm(obs[:, :2] - self.goals[task], dim=1)


class ConstantCritic(torch.nn.Module):
    def forward(self, obs: torch.Tensor, action: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0]) + 3.0


def save_critic(module: torch.nn.Module, folder, tasks, obs_dim=4, act_dim=2):
    folder.mkdir(parents=True, exist_ok=True)
    torch.jit.script(module).save(str(folder / "critic.pt"))
    (folder / "critic.json").write_text(json.dumps({
        "format_version": 1, "obs_dim": obs_dim, "act_dim": act_dim,
        "n_tasks": len(tasks), "tasks": tasks, "policy": "cuds", "step": 7}))
    return folder


@pytest.fixture
def cuds_build(tmp_path, point_source):
    spec = point_spec(tmp_path, point_source, sharing=[
        {"kind": "cuds", "percentile": 50},
        {"kind": "cds", "percentile": 50},
        {"kind": "uds"},
    ])
    manifest = api.build_file(spec)
    return tmp_path / "out", manifest


def test_weights_in_unit_interval_and_percentile_matches_numpy():
    rng = np.random.default_rng(0)
    q = rng.normal(size=500).astype(np.float32) * 10
    shared = rng.random(500) < 0.6
    w = conservative_weights(q, shared, 30.0, TauState(), 0.01, None, 0.995, 1)
    assert w.threshold == pytest.approx(np.percentile(q[~shared], 30.0))
    assert ((w.weight >= 0) & (w.weight <= 1)).all()
    assert (w.weight[~shared] == 1).all()
    assert np.allclose(w.weight[shared], sigmoid((q[shared] - w.threshold) / w.tau))
    assert w.value_scale == pytest.approx(np.std(q[~shared]), rel=1e-5)
    assert w.tau == pytest.approx(np.abs(w.delta[shared]).mean())  # inside the range: the running mean


def test_tau_running_average_decays_per_step_and_clips_relative_to_the_value_scale():
    s1 = TauState().update(20.0, steps=100, decay=0.995)
    assert s1.ema == 20.0
    s2 = s1.update(40.0, steps=100, decay=0.995)
    keep = 0.995**100
    assert s2.ema == pytest.approx(keep * 20 + (1 - keep) * 40)
    q = np.array([0.0, 10.0, 4.9, 5.1], np.float32)  # own spread 5, shared |delta| 0.1
    shared = np.array([False, False, True, True])
    w = conservative_weights(q, shared, 50, TauState(), 0.5, None, 0.995, 1)
    assert w.tau == pytest.approx(2.5)  # floor: half the own-row std
    w = conservative_weights(q * 100, shared, 50, TauState(), 0.5, None, 0.995, 1)
    assert w.tau == pytest.approx(250.0)  # the same range on a 100x value scale: the same weights
    w = conservative_weights(q, shared, 50, TauState(), 0.001, 0.01, 0.995, 1)
    assert w.tau == pytest.approx(0.05)  # ceiling: 1% of it
    flat = conservative_weights(np.full(4, 3.0, np.float32), shared, 50, TauState(), 0.01, None, 0.995, 1)
    assert flat.tau > 0 and np.allclose(flat.weight[shared], 0.5)  # no value scale: finite, undecided


def test_default_range_does_not_flatten_a_small_value_scale():
    """A task whose critic values span 0.3 gets selecting weights (an absolute floor of 1 gave ~0.5)."""
    rng = np.random.default_rng(1)
    q = rng.normal(size=2000).astype(np.float32) * 0.3
    shared = np.arange(2000) % 2 == 0
    defaults = ShareCUDS(kind="cuds")
    w = conservative_weights(q, shared, defaults.percentile, TauState(), defaults.tau_floor, defaults.tau_ceiling,
                             defaults.tau_decay, 5000)
    summary = weight_summary(w, shared, None)
    assert summary["share_below_0.3"] > 0.2 and summary["share_above_0.7"] > 0.2
    assert summary["share_below_0.3"] == pytest.approx((w.weight[shared] < 0.3).mean())


def test_equal_critic_gives_sigmoid_zero(cuds_build, tmp_path):
    out, manifest = cuds_build
    critic = save_critic(ConstantCritic(), tmp_path / "const", manifest["tasks"])
    api.rescore(out, "cuds", critic)
    for name in manifest["tasks"]:
        shared = pq.read_table(out / "cuds" / f"{name}.parquet", columns=["shared"]).column(0).to_numpy()
        w = read_round_weights(out, "cuds", name, 1)
        assert np.allclose(w[shared], 0.5)
        assert (w[~shared] == 1).all()


def test_rows_near_the_goal_get_higher_weights(cuds_build, tmp_path):
    """Remarks 4.1/4.2 in miniature: shared rows that pass task i's goal are kept, others not."""
    out, manifest = cuds_build
    critic = save_critic(GoalCritic(GOALS, 5.0), tmp_path / "goal", manifest["tasks"])
    record = api.rescore(out, "cuds", critic)
    checked = 0
    for i, name in enumerate(manifest["tasks"]):
        t = pq.read_table(out / "cuds" / f"{name}.parquet", columns=["obs", "shared"])
        obs = np.stack(t.column("obs").to_numpy(zero_copy_only=False))
        shared = t.column("shared").to_numpy()
        w = read_round_weights(out, "cuds", name, 1)
        dist = np.linalg.norm(obs[:, :2] - np.asarray(GOALS[i]), axis=1)
        near, far = shared & (dist < 0.75), shared & (dist > 2.0)
        if not (near.any() and far.any()):
            continue
        checked += 1
        assert w[near].min() > w[far].max()
        assert record["tasks"][name]["oracle_success_weighted"] >= manifest["policies"]["cuds"][
            "tasks"][name]["oracle_success_shared"]
    assert checked >= 2


def test_cuds_rescoring_never_reads_oracle_labels(cuds_build, tmp_path):
    out, manifest = cuds_build
    critic = save_critic(GoalCritic(GOALS, 2.0), tmp_path / "goal", manifest["tasks"])
    api.rescore(out, "cuds", critic, round=1)
    before = {n: read_round_weights(out, "cuds", n, 1) for n in manifest["tasks"]}
    for p in (out / "cuds" / "oracle").glob("*.parquet"):
        p.write_bytes(b"garbage: must not be read to make weights")
    import relabel.rounds as rounds

    real = rounds.pq.read_table

    def guarded(path, *a, **k):
        if "oracle" in str(path):
            raise AssertionError("oracle read")
        return real(path, *a, **k)

    rounds.pq.read_table = guarded
    try:
        (out / "cuds" / "oracle").rename(out / "cuds" / "oracle-hidden")
        api.rescore(out, "cuds", critic, round=1)
    finally:
        rounds.pq.read_table = real
    for n in manifest["tasks"]:
        assert np.array_equal(before[n], read_round_weights(out, "cuds", n, 1))


def test_interrupted_rescore_keeps_previous_round(cuds_build, tmp_path, monkeypatch):
    out, manifest = cuds_build
    critic = save_critic(GoalCritic(GOALS, 2.0), tmp_path / "goal", manifest["tasks"])
    api.rescore(out, "cuds", critic)
    kept = {n: read_round_weights(out, "cuds", n, 1) for n in manifest["tasks"]}
    import relabel.rounds as rounds

    calls = {"n": 0}
    real = rounds.write_parquet

    def failing(path, table):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        real(path, table)

    monkeypatch.setattr(rounds, "write_parquet", failing)
    other = save_critic(ConstantCritic(), tmp_path / "const", manifest["tasks"])
    with pytest.raises(KeyboardInterrupt):
        api.rescore(out, "cuds", other, round=1)
    assert not (out / "cuds" / "rounds" / "2").exists()
    assert [p.name for p in (out / "cuds" / "rounds").iterdir()] == ["1"]
    for n in manifest["tasks"]:
        assert np.array_equal(kept[n], read_round_weights(out, "cuds", n, 1))
    assert [r["round"] for r in api.read_manifest(out)["policies"]["cuds"]["rounds"]] == [1]


def test_rescore_errors(cuds_build, tmp_path):
    out, manifest = cuds_build
    wrong = save_critic(ConstantCritic(), tmp_path / "wrong", ["x", "y", "z"])
    with pytest.raises(OutputError, match="critic tasks"):
        api.rescore(out, "cuds", wrong)
    ok = save_critic(ConstantCritic(), tmp_path / "ok", manifest["tasks"])
    with pytest.raises(OutputError, match="policy 'uds' is not rescored"):
        api.rescore(out, "uds", ok)
    with pytest.raises(OutputError, match="not a critic artifact"):
        api.rescore(out, "cuds", tmp_path)
    assert load_critic(ok).meta["step"] == 7


def test_inspect_shows_rounds_with_kept_mass(cuds_build, tmp_path):
    from typer.testing import CliRunner

    from relabel.cli import app

    out, manifest = cuds_build
    critic = save_critic(ConstantCritic(), tmp_path / "const", manifest["tasks"])
    result = CliRunner().invoke(app, ["rescore", str(out), "--policy", "cuds", "--critic", str(critic), "-q"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(app, ["inspect", str(out)])
    assert "cuds: rescoring rounds" in result.output
    assert "0.500" in result.output  # sigmoid(0) on every shared row
    runs = tmp_path / "run-rounds"
    api.rescore(out, "cuds", critic, rounds_dir=runs)
    assert (runs / "1" / "g0.parquet").exists() and (runs / "rounds.json").exists()
    result = CliRunner().invoke(app, ["inspect", str(out), "--rounds", str(runs)])
    assert result.exit_code == 0 and "cuds: rescoring rounds" in result.output


@pytest.mark.parametrize("magnitude", [1e30, 1e36, 3e38])
def test_weights_are_finite_for_any_finite_q_and_warn_nothing(magnitude):
    import warnings

    from relabel.scoring import TauState, conservative_weights

    rng = np.random.default_rng(0)
    q = (rng.uniform(-1, 1, 200) * magnitude).astype(np.float32)
    assert np.isfinite(q).all()
    shared = rng.random(200) < 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning on stderr either
        w = conservative_weights(q, shared, 50.0, TauState(), 0.01, None, 0.995, 10)
    assert np.isfinite(w.weight).all() and ((w.weight >= 0) & (w.weight <= 1)).all()
    assert np.isfinite(w.delta).all() and np.isfinite(w.tau)
    assert (w.weight[~shared] == 1).all()
    # order is kept: a larger Q never gets a smaller weight
    order = np.argsort(q[shared])
    assert (np.diff(w.weight[shared][order]) >= 0).all()
