"""TD3+BC's loss pieces against plain loops, its policy delay and target actor, and its critic export."""

from __future__ import annotations

import pytest
import torch

from tests.train.test_agent import random_batch  # the same OBS, ACT and TASKS
from train.agent import Agent
from train.algos.td3bc import actor_loss, smoothed_actions
from train.checkpoint import load_critic
from train.config import make_config, read_config_file

R, B, OBS, ACT, TASKS = 2, 6, 3, 2, 3


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def small_config(**changes):
    base = dict(algorithm="td3bc", actor_hidden=(16, 16), critic_hidden=(16, 16), batch_per_task=8, eval_episodes=0)
    return make_config("cpu", **{"precision": "fp32", **base, **changes})


def test_actor_loss_matches_loop(gen):
    q, w = torch.randn(R, B, generator=gen) * 4, torch.rand(R, B, generator=gen)
    a, data = torch.rand(R, B, ACT, generator=gen) * 2 - 1, torch.rand(R, B, ACT, generator=gen) * 2 - 1
    got = actor_loss(q, a, data, w, 2.5)
    for r in range(R):
        lam = 2.5 / (sum(abs(q[r, b].item()) for b in range(B)) / B)
        terms = [w[r, b].item() * (sum((a[r, b, j] - data[r, b, j]).item() ** 2 for j in range(ACT)) / ACT
                                   - lam * q[r, b].item()) for b in range(B)]  # fmt: skip
        assert got[r].item() == pytest.approx(sum(terms) / B, rel=1e-5)


def test_smoothing_noise_is_clipped_and_actions_stay_in_the_box():
    target = torch.tensor([[[0.9, -0.2], [0.0, 0.0]]])
    normals = torch.tensor([[[10.0, -10.0], [0.5, -0.5]]])
    got = smoothed_actions(target, normals, sigma=0.2, clip=0.5)
    torch.testing.assert_close(got, torch.tensor([[[1.0, -0.7], [0.1, -0.1]]]))


def test_actor_and_targets_move_only_on_the_delayed_updates(gen):
    model = Agent(small_config(td3bc_policy_delay=2), OBS, ACT, TASKS, n_runs=2)
    assert model.actor_target is not None
    for step in range(4):
        actor = [p.detach().clone() for p in model.nets["actor"].parameters()]
        critic_target = [p.clone() for p in model.target.parameters()]
        actor_target = [p.clone() for p in model.actor_target.parameters()]
        metrics = model.update(random_batch(gen, 2, 12))
        assert torch.isfinite(metrics["policy_loss"]).all()
        moved = step % 2 == 0
        for before, net in ((actor, model.nets["actor"]), (critic_target, model.target),
                            (actor_target, model.actor_target)):  # fmt: skip
            same = all(torch.equal(b, p) for b, p in zip(before, net.parameters(), strict=True))
            assert same != moved, (step, net)


def test_flat_keys_load_from_a_config_file(tmp_path):
    path = tmp_path / "td3bc.yaml"
    path.write_text("algorithm: td3bc\ntd3bc_alpha: 1.0\ntd3bc_policy_delay: 3\nactor_lr: 3.0e-4\n")
    cfg = make_config("cpu", path)
    assert (cfg.algorithm, cfg.td3bc_alpha, cfg.td3bc_policy_delay) == ("td3bc", 1.0, 3)  # type: ignore[attr-defined]
    assert read_config_file(path)["td3bc_alpha"] == 1.0
    with pytest.raises(Exception, match="td3bc_policy_delay"):
        make_config("cpu", td3bc_policy_delay=0)


def test_exported_critic_is_the_min_over_the_twins(gen, tmp_path):
    """CUDS rescoring reads the artifact; TD3+BC's is the same twin critic as every algorithm's."""
    from train.checkpoint import export_critic

    model = Agent(small_config(), OBS, ACT, TASKS, n_runs=2)
    for _ in range(3):
        model.update(random_batch(gen, 2, 12))
    batch = random_batch(gen, 2, 20)
    export_critic(model, 1, tmp_path / "critic", ["a", "b", "c"], "cuds", 3)
    module, meta = load_critic(tmp_path / "critic")
    assert meta["algorithm"] == "td3bc"
    with torch.no_grad():
        got = module(batch.obs[1], batch.action[1], batch.task[1])
    torch.testing.assert_close(got, model.q(batch.obs, batch.action, batch.task)[1], rtol=1e-5, atol=1e-6)


def test_policy_improves_over_behaviour_where_q_says_so(gen):
    """One task, terminal rows, reward = first action coordinate: with a small BC weight the actor's
    action moves toward +1 on that coordinate, beyond the data's mean (0)."""
    model = Agent(small_config(td3bc_alpha=10.0, critic_lr=3e-3, actor_lr=3e-3), OBS, ACT, 1)
    batch = random_batch(gen, 1, 64)
    batch.task[:] = 0
    batch.terminal[:] = 1.0
    batch.weight[:] = 1.0
    batch.reward = batch.action[..., 0].clone()
    for _ in range(300):
        model.update(batch)
    assert model.act(batch.obs, batch.task)[..., 0].mean().item() > 0.3
