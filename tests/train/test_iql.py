"""IQL's loss pieces against plain loops, what row weights do to them, and that it learns."""

from __future__ import annotations

import math

import pytest
import torch

from train.agent import Agent
from train.algos.iql import advantage_weights, awr_loss, expectile_loss
from train.config import make_config
from train.losses import Batch, gaussian_log_prob

R, B, ACT = 2, 6, 2


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def test_expectile_loss_matches_loop(gen):
    diff, w = torch.randn(R, B, generator=gen), torch.rand(R, B, generator=gen)
    got = expectile_loss(diff, 0.7, w)
    for r in range(R):
        want = sum(w[r, b].item() * (0.3 if diff[r, b] < 0 else 0.7) * diff[r, b].item() ** 2 for b in range(B)) / B
        assert got[r].item() == pytest.approx(want, rel=1e-5)


def test_advantage_weighted_regression_matches_loop(gen):
    adv, logp = torch.randn(R, B, generator=gen) * 3, torch.randn(R, B, generator=gen)
    w = torch.rand(R, B, generator=gen)
    aw = advantage_weights(adv, 3.0, 20.0)
    got = awr_loss(logp, aw, w)
    for r in range(R):
        terms = []
        for b in range(B):
            a = min(math.exp(3.0 * adv[r, b].item()), 20.0)
            assert aw[r, b].item() == pytest.approx(a, rel=1e-5)
            terms.append(-w[r, b].item() * a * logp[r, b].item())
        # the terms have both signs: float32 rounding is relative to their size, not to their sum
        scale = sum(abs(t) for t in terms) / B
        assert got[r].item() == pytest.approx(sum(terms) / B, rel=1e-5, abs=1e-6 * scale)


def test_gaussian_log_prob_matches_torch(gen):
    mean, log_std, x = (torch.randn(4, ACT, generator=gen) for _ in range(3))
    want = torch.distributions.Normal(mean, log_std.exp()).log_prob(x).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(mean, log_std, x), want)


@pytest.mark.parametrize("piece", ["value", "pi"])
def test_zero_weight_removes_a_row(gen, piece):
    x = torch.randn(R, B, generator=gen, requires_grad=True)
    w = torch.rand(R, B, generator=gen)
    w[:, 2] = 0.0

    def loss(values: torch.Tensor) -> torch.Tensor:
        if piece == "value":
            return expectile_loss(values, 0.7, w)
        return awr_loss(values, torch.ones(R, B), w)

    (grad,) = torch.autograd.grad(loss(x).sum(), x)
    assert torch.all(grad[:, 2] == 0)
    changed = x.detach().clone()
    changed[:, 2] += 100.0
    torch.testing.assert_close(loss(changed), loss(x.detach()))


def test_iql_learns_and_ranks_rewarded_transitions_above_unrewarded(gen):
    """A one-step problem: reward 1 (terminal) where obs[0] > 0, else 0 (terminal). IQL's losses
    fall, Q ranks the rewarded rows above the others, and the row weights enter the losses."""
    cfg = make_config("cpu", algorithm="iql", actor_hidden=(32, 32), critic_hidden=(32, 32), critic_lr=1e-3,
                      actor_lr=1e-3, eval_episodes=0)  # fmt: skip
    n = 64
    obs = torch.randn(1, n, 3, generator=gen)
    reward = (obs[..., 0] > 0).float()
    batch = Batch(obs=obs, action=torch.rand(1, n, ACT, generator=gen) * 2 - 1, reward=reward,
                  next_obs=torch.randn(1, n, 3, generator=gen), terminal=torch.ones(1, n), weight=torch.ones(1, n),
                  task=torch.zeros(1, n, dtype=torch.long))  # fmt: skip
    model = Agent(cfg, 3, ACT, 1, seeds=[1])
    trace = [model.update(batch) for _ in range(250)]
    first = {k: torch.stack([t[k] for t in trace[:20]]).mean().item() for k in ("q_loss", "value_loss")}
    last = {k: torch.stack([t[k] for t in trace[-20:]]).mean().item() for k in ("q_loss", "value_loss")}
    assert last["q_loss"] < 0.2 * first["q_loss"] and last["value_loss"] < first["value_loss"]
    q = model.q(batch.obs, batch.action, batch.task)[0]
    rewarded = reward[0].bool()
    assert q[rewarded].min() > q[~rewarded].max() - 0.2
    assert q[rewarded].mean() - q[~rewarded].mean() > 0.7
    halved = batch.map(lambda v: v)
    halved.weight = torch.full((1, n), 0.5)
    full, half = Agent(cfg, 3, ACT, 1), Agent(cfg, 3, ACT, 1)
    full.load_state_dict(model.state_dict())
    half.load_state_dict(model.state_dict())
    got, want = half.update(halved), full.update(batch)
    for key in ("q_loss", "value_loss", "policy_loss"):
        torch.testing.assert_close(got[key], 0.5 * want[key], rtol=1e-5, atol=1e-7)


def test_imitation_diagnostics_on_a_known_own_shared_split():
    """Own rows weigh 2, shared rows 0.5 (and one shared row 8): the statistics are known."""
    from train.losses import imitation_diagnostics

    shared = torch.tensor([[0, 0, 0, 0, 1, 1, 1, 1], [0] * 8], dtype=torch.float32)
    adv = torch.tensor([[2, 2, 2, 2, 0.5, 0.5, 0.5, 8.0], [1] * 8])
    d = imitation_diagnostics(adv, adv, shared)
    torch.testing.assert_close(d["adv_weight_own_mean"], torch.tensor([2.0, 1.0]))
    torch.testing.assert_close(d["adv_weight_shared_mean"], torch.tensor([9.5 / 4, 0.0]))
    torch.testing.assert_close(d["adv_weight_shared_p90"][0], torch.quantile(torch.tensor([0.5, 0.5, 0.5, 8.0]), 0.9))
    mass = adv.sum(-1)
    torch.testing.assert_close(d["imitation_ess"], mass.square() / adv.square().sum(-1) / 8)
    torch.testing.assert_close(d["imitation_ess"][1], torch.tensor(1.0))  # flat weights: cloning
    torch.testing.assert_close(d["adv_weight_ess"], d["imitation_ess"])  # here imitation = adv weights
    own_only = imitation_diagnostics(adv, adv * (1 - shared), shared)  # an actor imitating own rows only
    torch.testing.assert_close(own_only["adv_weight_ess"], d["adv_weight_ess"])
    torch.testing.assert_close(own_only["actor_shared_share"], torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(d["actor_shared_share"], torch.tensor([9.5 / 17.5, 0.0]))


def _shared_batch(gen, n=32):
    obs = torch.randn(1, n, 3, generator=gen)
    shared = (torch.arange(n) >= n // 2).float()[None]
    return Batch(obs=obs, action=torch.rand(1, n, ACT, generator=gen) * 2 - 1, reward=(obs[..., 0] > 0).float(),
                 next_obs=torch.randn(1, n, 3, generator=gen), terminal=torch.ones(1, n), weight=torch.ones(1, n),
                 task=torch.zeros(1, n, dtype=torch.long), shared=shared)  # fmt: skip


@pytest.mark.parametrize(("actor", "imitates_shared"), [("awr", True), ("qmax", False)])
def test_only_awr_imitates_the_actions_of_shared_rows(gen, actor, imitates_shared):
    """The actor's gradient changes with a shared row's action under AWR, never under qmax."""
    cfg = make_config("cpu", algorithm="iql", actor_hidden=(16,), critic_hidden=(16,), eval_episodes=0,
                      iql_actor=actor, precision="fp32")  # fmt: skip
    batch = _shared_batch(gen)
    moved = batch.map(lambda v: v)
    moved.action = batch.action.clone()
    moved.action[:, 16:] = -batch.action[:, 16:]  # other actions on the shared rows only

    def actor_grad(b):
        model = Agent(cfg, 3, ACT, 1, seeds=[4])
        model.update(b)
        return torch.cat([p.grad.flatten() for p in model.nets["actor"].parameters() if p.grad is not None])

    same = torch.allclose(actor_grad(batch), actor_grad(moved))
    assert same != imitates_shared
    metrics = Agent(cfg, 3, ACT, 1, seeds=[4]).update(batch)
    if actor == "qmax":
        assert metrics["actor_shared_share"].item() == 0.0
    else:
        assert 0.3 < metrics["actor_shared_share"].item() < 0.7  # flat weights: about half


def test_qmax_actor_moves_toward_the_higher_q_action(gen):
    """A bandit whose reward is the action's first coordinate: after training, the qmax actor's
    action is larger there than the AWR actor's, which clones uniform random actions."""
    n = 128
    obs = torch.zeros(1, n, 3)
    action = torch.rand(1, n, ACT, generator=gen) * 2 - 1
    batch = Batch(obs=obs, action=action, reward=action[..., 0], next_obs=obs, terminal=torch.ones(1, n),
                  weight=torch.ones(1, n), task=torch.zeros(1, n, dtype=torch.long))  # fmt: skip
    chosen = {}
    for actor in ("awr", "qmax"):
        cfg = make_config("cpu", algorithm="iql", actor_hidden=(32,), critic_hidden=(32, 32), critic_lr=3e-3,
                          actor_lr=3e-3, eval_episodes=0, iql_actor=actor, iql_temperature=0.1,
                          precision="fp32")  # fmt: skip
        model = Agent(cfg, 3, ACT, 1, seeds=[2])
        for _ in range(150):
            model.update(batch)
        chosen[actor] = model.act(obs[:, :1], batch.task[:, :1])[0, 0, 0].item()
    assert chosen["qmax"] > chosen["awr"] + 0.2
