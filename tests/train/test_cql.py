"""CQL's loss pieces against plain per-row loops, and what row weights do to them."""

from __future__ import annotations

import math

import pytest
import torch

from train.algos.cql import alpha_loss, alpha_prime_loss, conservative_loss, cql_penalty, policy_loss
from train.losses import clip_targets, q_loss, squashed_sample, td_target

R, K, B, S = 2, 2, 5, 7
OBS, ACT, TASKS = 3, 2, 3


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


# --- loss pieces vs loops -------------------------------------------------------------------


def test_td_target_matches_loop(gen):
    rewards, terminals = torch.randn(R, B, generator=gen), (torch.rand(R, B, generator=gen) < 0.5)
    next_value = torch.randn(R, B, generator=gen)
    got = td_target(rewards, terminals.float(), next_value, 0.9)
    for r in range(R):
        for b in range(B):
            want = rewards[r, b] + 0.9 * (0.0 if terminals[r, b] else 1.0) * next_value[r, b]
            assert got[r, b].item() == pytest.approx(want.item(), rel=1e-6, abs=1e-6)


def test_q_loss_matches_loop(gen):
    q, y, w = torch.randn(R, K, B, generator=gen), torch.randn(R, B, generator=gen), torch.rand(R, B)
    got = q_loss(q, y, w)
    for r in range(R):
        total = 0.0
        for b in range(B):
            total += w[r, b].item() * sum((q[r, k, b].item() - y[r, b].item()) ** 2 for k in range(K))
        assert got[r].item() == pytest.approx(total / B, rel=1e-5)


def test_cql_penalty_matches_loop(gen):
    q_s, logd = torch.randn(R, K, B, S, generator=gen), torch.randn(R, B, S, generator=gen)
    q_d, w = torch.randn(R, K, B, generator=gen), torch.rand(R, B, generator=gen)
    for temp in (1.0, 0.5):
        got = cql_penalty(q_s, logd, q_d, w, temp)
        for r in range(R):
            for k in range(K):
                total = 0.0
                for b in range(B):
                    terms = [math.exp((q_s[r, k, b, j] - logd[r, b, j]).item() / temp) for j in range(S)]
                    lse = temp * math.log(sum(terms))
                    total += w[r, b].item() * (lse - q_d[r, k, b].item())
                assert got[r, k].item() == pytest.approx(total / B, rel=1e-5, abs=1e-6)


def test_conservative_and_lagrange_losses(gen):
    gaps, ap = torch.randn(R, K, generator=gen), torch.rand(R, generator=gen)
    fixed = conservative_loss(gaps, 5.0, None, 3.0)
    lagr = conservative_loss(gaps, 5.0, ap, 3.0)
    log_ap = torch.log(ap)
    ap_loss = alpha_prime_loss(log_ap, gaps, 5.0, 3.0)
    for r in range(R):
        assert fixed[r].item() == pytest.approx(5.0 * (gaps[r, 0] + gaps[r, 1]).item(), rel=1e-6)
        want = sum(ap[r].item() * 5.0 * (gaps[r, k].item() - 3.0) for k in range(K))
        assert lagr[r].item() == pytest.approx(want, rel=1e-5)
        assert ap_loss[r].item() == pytest.approx(-0.5 * want, rel=1e-5)


def test_policy_and_alpha_loss_match_loop(gen):
    logp, qpi = torch.randn(R, B, generator=gen), torch.randn(R, B, generator=gen)
    alpha, w = torch.rand(R, generator=gen), torch.rand(R, B, generator=gen)
    log_alpha = torch.randn(R, generator=gen)
    got_pi, got_a = policy_loss(logp, qpi, alpha, w), alpha_loss(log_alpha, logp, -2.0)
    for r in range(R):
        want = sum(w[r, b] * (alpha[r] * logp[r, b] - qpi[r, b]) for b in range(B)) / B
        assert got_pi[r].item() == pytest.approx(want.item(), rel=1e-5)
        want_a = -sum(log_alpha[r] * (logp[r, b] - 2.0) for b in range(B)) / B
        assert got_a[r].item() == pytest.approx(want_a.item(), rel=1e-5)


def test_squashed_sample_log_density_matches_formula(gen):
    mean, log_std = torch.randn(4, ACT, generator=gen), torch.randn(4, ACT, generator=gen) * 0.3
    noise = torch.randn(4, ACT, generator=gen)
    actions, logp = squashed_sample(mean, log_std, noise)
    for i in range(4):
        total = 0.0
        for d in range(ACT):
            std = math.exp(log_std[i, d].item())
            u = mean[i, d].item() + std * noise[i, d].item()
            gauss = -0.5 * noise[i, d].item() ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)
            total += gauss - math.log(1 - math.tanh(u) ** 2)
            assert actions[i, d].item() == pytest.approx(math.tanh(u), rel=1e-5, abs=1e-6)
        assert logp[i].item() == pytest.approx(total, rel=1e-4, abs=1e-4)


# --- weights --------------------------------------------------------------------------------


def test_unit_weights_equal_unweighted_losses(gen):
    q, y = torch.randn(R, K, B, generator=gen), torch.randn(R, B, generator=gen)
    ones = torch.ones(R, B)
    plain = ((q - y[:, None]) ** 2).sum(1).mean(-1)
    torch.testing.assert_close(q_loss(q, y, ones), plain)
    q_s, logd = torch.randn(R, K, B, S, generator=gen), torch.randn(R, B, S, generator=gen)
    plain_gap = torch.logsumexp(q_s - logd[:, None], -1).mean(-1) - q.mean(-1)
    torch.testing.assert_close(cql_penalty(q_s, logd, q, ones, 1.0), plain_gap)
    logp = torch.randn(R, B, generator=gen)
    alpha = torch.rand(R, generator=gen)
    torch.testing.assert_close(policy_loss(logp, y, alpha, ones), (alpha[:, None] * logp - y).mean(-1))


@pytest.mark.parametrize("piece", ["q", "cql", "pi"])
def test_zero_weight_removes_a_row(gen, piece):
    q = torch.randn(R, K, B, generator=gen, requires_grad=True)
    y, q_s = torch.randn(R, B, generator=gen), torch.randn(R, K, B, S, generator=gen)
    logd, logp = torch.randn(R, B, S, generator=gen), torch.randn(R, B, generator=gen)
    w = torch.rand(R, B, generator=gen)
    w[:, 2] = 0.0

    def loss(q_values: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        if piece == "q":
            return q_loss(q_values, y, w)
        if piece == "cql":
            return cql_penalty(q_s, logd, q_values, w, 1.0).sum(-1)
        return policy_loss(logp, q_values[:, 0], torch.ones(R), w)

    (grad,) = torch.autograd.grad(loss(q, w).sum(), q)
    assert torch.all(grad[:, :, 2] == 0)
    changed = q.detach().clone()
    changed[:, :, 2] += 100.0
    torch.testing.assert_close(loss(changed, w), loss(q.detach(), w))


def test_clip_targets_bounds_each_run():
    y = torch.tensor([[-5.0, 0.5, 200.0], [-1.0, 3.0, 7.0]])
    out = clip_targets(y, torch.tensor([0.0, -2.0]), torch.tensor([100.0, 5.0]))
    assert torch.equal(out, torch.tensor([[0.0, 0.5, 100.0], [-1.0, 3.0, 5.0]]))
    assert clip_targets(y, None, None) is y
