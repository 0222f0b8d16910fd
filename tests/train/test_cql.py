"""Loss pieces against plain per-row loops; stacked runs against separate runs; bf16 vs fp32."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable

import pytest
import torch

import train.cql
from train import kernels
from train.config import make_config
from train.cql import (
    CQL,
    Batch,
    alpha_loss,
    alpha_prime_loss,
    conservative_loss,
    cql_penalty,
    policy_loss,
    q_loss,
    squashed_sample,
    td_target,
)
from train.networks import critic_values, mlp, stacked_mlp

R, K, B, S = 2, 2, 5, 7
OBS, ACT, TASKS = 3, 2, 3


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def small_config(**changes):
    base = dict(
        actor_hidden=(32, 32),
        critic_hidden=(32, 32),
        n_sampled_actions=4,
        batch_per_task=8,
        eval_episodes=0,
    )
    return make_config("cpu", **{**base, **changes})


def random_batch(g: torch.Generator, runs: int, rows: int) -> Batch:
    return Batch(
        obs=torch.randn(runs, rows, OBS, generator=g),
        action=torch.rand(runs, rows, ACT, generator=g) * 2 - 1,
        reward=(torch.rand(runs, rows, generator=g) < 0.3).float(),
        next_obs=torch.randn(runs, rows, OBS, generator=g),
        terminal=(torch.rand(runs, rows, generator=g) < 0.1).float(),
        weight=torch.rand(runs, rows, generator=g),
        task=torch.randint(0, TASKS, (runs, rows), generator=g),
    )


# --- loss pieces vs loops -------------------------------------------------------------------


def test_td_target_matches_loop(gen):
    rewards, terminals = torch.randn(R, B, generator=gen), (torch.rand(R, B, generator=gen) < 0.5)
    next_q, next_logp = torch.randn(R, B, generator=gen), torch.randn(R, B, generator=gen)
    alpha = torch.rand(R, generator=gen)
    for backup in (False, True):
        got = td_target(rewards, terminals.float(), next_q, next_logp, alpha, 0.9, backup)
        for r in range(R):
            for b in range(B):
                v = next_q[r, b] - (alpha[r] * next_logp[r, b] if backup else 0.0)
                want = rewards[r, b] + 0.9 * (0.0 if terminals[r, b] else 1.0) * v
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


@pytest.mark.parametrize("per_member", [True, False])
def test_critic_values_match_per_row_mlp(gen, per_member):
    sizes = [OBS + TASKS + ACT, 8, 6, 1]
    layers = [
        (torch.randn(R, K, i, o, generator=gen), torch.randn(R, K, o, generator=gen))
        for i, o in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    x = torch.randn(R, B, OBS + TASKS, generator=gen)
    actions = torch.randn(R, B, S, ACT, generator=gen)
    got = critic_values(layers, x, actions, per_member)
    assert got.shape == (R, K, B, S)
    for r in range(R):
        for k in range(K):
            for b in range(B):
                for j in range(S):
                    h = torch.cat([x[r, b], actions[r, b, j]])
                    for i, (w, bias) in enumerate(layers):
                        h = h @ w[r, k] + bias[r, k]
                        h = torch.relu(h) if i < len(layers) - 1 else h
                    assert got[r, k, b, j].item() == pytest.approx(h.item(), rel=1e-4, abs=1e-4)


def assert_matches_plain_autograd(
    run: Callable[[torch.dtype, bool], list[torch.Tensor]], bf16_bound: float
) -> None:
    """``run(dtype, written_out)`` -> outputs and gradients. Written-out equals plain autograd in
    fp32; in bf16 it is at least as close to plain fp32 as plain bf16 is (and under ``bf16_bound``)."""
    reference = run(torch.float32, False)
    for got, want in zip(run(torch.float32, True), reference, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)

    def errors(values: list[torch.Tensor]) -> list[float]:
        return [((v - r).norm() / r.norm()).item() for v, r in zip(values, reference, strict=True)]

    ours, plain = errors(run(torch.bfloat16, True)), errors(run(torch.bfloat16, False))
    for our_error, plain_error in zip(ours, plain, strict=True):
        assert our_error < bf16_bound, (ours, plain)
        assert our_error <= 1.25 * plain_error + 1e-3


def plain_mlp(x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        x = torch.relu(x) if i < len(layers) - 1 else x
    return x


@pytest.mark.parametrize("input_grad", [True, False])
@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("sizes", [(9, 24, 37, 1), (16, 24, 3), (5, 1)], ids=["critic", "actor", "one-layer"])
def test_member_mlp_matches_plain_autograd(gen, monkeypatch, native, sizes, input_grad):
    """:func:`mlp` (fused forward, written-out backward, native kernels or their torch
    equivalents) gives plain autograd's outputs and gradients: equal in fp32, and in bf16 at
    least as close to the fp32 values as plain bf16 autograd is. Without an input gradient
    (the critic's training pass) the first layer's gradients come from a different kernel."""
    if native and not kernels.available():
        pytest.skip("native kernels not built here")
    monkeypatch.setattr("train.kernels.available", lambda: native)
    x0 = torch.randn(300, sizes[0], generator=gen)
    params0 = []
    for i, o in zip(sizes[:-1], sizes[1:], strict=True):
        params0 += [torch.randn(i, o, generator=gen) * 0.4, torch.randn(o, generator=gen) * 0.3]
    probe = torch.linspace(-1, 1, sizes[-1])

    def run(dtype: torch.dtype, written_out: bool) -> list[torch.Tensor]:
        x = x0.clone().requires_grad_(input_grad)
        params = [t.clone().requires_grad_(True) for t in params0]
        layers = [(w.to(dtype), b.to(dtype)) for w, b in zip(params[0::2], params[1::2], strict=True)]
        y = mlp(x, layers) if written_out else plain_mlp(x.to(dtype), layers)
        (y.float() * probe).sum().backward()
        return [y.float(), *([x.grad] if input_grad else []), *(p.grad for p in params)]

    if len(sizes) > 2:  # the ReLU masks are exercised
        first = x0 @ params0[0] + params0[1]
        assert (first < 0).any() and (first > 0).any()
    assert_matches_plain_autograd(run, bf16_bound=0.1)


@pytest.mark.parametrize("first", ["linear", "relu", "relu+row_bias"])
@pytest.mark.parametrize("input_grad", [True, False])
@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("sizes", [(6, 24, 37, 1), (7, 24, 3)], ids=["critic", "actor"])
def test_stacked_mlp_matches_plain_autograd(gen, monkeypatch, native, sizes, input_grad, first):
    """:func:`stacked_mlp` (one bmm per layer, written-out backward) gives plain autograd's
    outputs and gradients for every network of the stack: equal in fp32, and in bf16 at least as
    close to fp32 as plain bf16 autograd is. ``first``: what comes before the first layer
    (nothing; a ReLU; a per-row-group bias, the critic's state part, then a ReLU)."""
    relu_input = first != "linear"
    if native and not kernels.available():
        pytest.skip("native kernels not built here")
    monkeypatch.setattr("train.kernels.available", lambda: native)
    runs, members, rows, groups = 3, 2, 150, 30
    x0 = torch.randn(runs * members, rows, sizes[0], generator=gen)
    row_bias0 = torch.randn(runs * members, groups, sizes[0], generator=gen) if first == "relu+row_bias" else None
    params0 = []
    for i, o in zip(sizes[:-1], sizes[1:], strict=True):
        params0 += [
            torch.randn(runs, members, i, o, generator=gen) * 0.4,
            torch.randn(runs, members, o, generator=gen) * 0.3,
        ]
    probe = torch.linspace(-0.5, 1, rows * sizes[-1]).view(rows, sizes[-1])  # no zero sum: b's gradient

    def plain(
        x: torch.Tensor, bias: torch.Tensor | None, layers: list[tuple[torch.Tensor, torch.Tensor]]
    ) -> torch.Tensor:
        if bias is not None:
            x = (x.view(runs * members, groups, -1, x.shape[-1]) + bias.unsqueeze(2)).view(x.shape)
        h = torch.relu(x) if relu_input else x
        for i, (w, b) in enumerate(layers):
            h = torch.baddbmm(b.reshape(runs * members, 1, -1), h, w.reshape(runs * members, *w.shape[2:]))
            h = torch.relu(h) if i < len(layers) - 1 else h
        return h

    def run(dtype: torch.dtype, written_out: bool) -> list[torch.Tensor]:
        x = x0.clone().requires_grad_(input_grad)
        bias = None if row_bias0 is None else row_bias0.clone().requires_grad_(True)
        params = [t.clone().requires_grad_(True) for t in params0]
        layers = [(w.to(dtype), b.to(dtype)) for w, b in zip(params[0::2], params[1::2], strict=True)]
        if written_out:
            y = stacked_mlp(x, layers, relu_input, bias)
        else:
            y = plain(x.to(dtype), None if bias is None else bias.to(dtype), layers)
        (y.float() * probe).sum().backward()
        inputs = [x.grad] if input_grad else []
        return [y.float(), *inputs, *([] if bias is None else [bias.grad]), *(p.grad for p in params)]

    assert_matches_plain_autograd(run, bf16_bound=0.2)  # bf16 itself is this coarse here (plain: ~0.1)


def test_member_mlp_skips_gradients_nobody_needs(gen):
    """Frozen weights (the actor's view of the critic) get no gradient; inputs still do."""
    x = torch.randn(50, 8, generator=gen, requires_grad=True)
    layers = [(torch.randn(8, 16, generator=gen), torch.randn(16, generator=gen)),
              (torch.randn(16, 1, generator=gen), torch.randn(1, generator=gen))]  # fmt: skip
    mlp(x, layers).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(t.grad is None for layer in layers for t in layer)


def test_run_threads_do_not_change_the_update(gen):
    """Chunks of runs trained on several threads at once give what one thread gives."""
    cfg = small_config(cql_lagrange=True)
    one = CQL(cfg, OBS, ACT, TASKS, n_runs=4, seeds=[0, 1, 2, 3], run_chunk=1, run_threads=1)
    many = CQL(cfg, OBS, ACT, TASKS, n_runs=4, seeds=[0, 1, 2, 3], run_chunk=1, run_threads=3)
    assert one._pool is None and many.run_threads == 3
    for _ in range(3):
        batch = random_batch(gen, 4, 12)
        got, want = many.update(batch), one.update(batch)
        for key in want:
            torch.testing.assert_close(got[key], want[key], rtol=1e-6, atol=1e-6)
    for mine, theirs in zip(many.critic.parameters(), one.critic.parameters(), strict=True):
        torch.testing.assert_close(mine, theirs, rtol=1e-6, atol=1e-6)


def test_plain_autograd_bmm_path_gives_the_written_out_updates(gen, monkeypatch):
    """The bmm path as plain autograd ops (what CUDA runs) trains like the CPU's written-out
    stacked functions: the GPU code stays covered by CPU tests."""
    cfg = small_config(cql_lagrange=True)
    written = CQL(cfg, OBS, ACT, TASKS, n_runs=3, seeds=[0, 1, 2], per_member=False)
    plain = CQL(cfg, OBS, ACT, TASKS, n_runs=3, seeds=[0, 1, 2], per_member=False)
    for _ in range(3):
        batch = random_batch(gen, 3, 12)
        want = written.update(batch)
        with monkeypatch.context() as patch:
            patch.setattr("train.networks._written_out", lambda t: False)
            got = plain.update(batch)
        for key in want:
            torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-5)
    for net in ("actor", "critic"):
        for mine, theirs in zip(getattr(plain, net).parameters(), getattr(written, net).parameters(), strict=True):
            torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_allocator_tuning_applies_on_linux():
    from train.runtime import tune_allocator

    assert tune_allocator() is True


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


# --- the stacked model ----------------------------------------------------------------------


def large_passes_only(monkeypatch) -> None:
    """Make the tiny test shapes take the default CPU split of the paper shape: the critic pass
    over all sampled actions (12 rows x 13 actions x 32 units per member) runs member by
    member, the one-action passes (12 x 32) one bmm per layer."""
    monkeypatch.setattr(train.cql, "PER_MEMBER_MIN_ELEMENTS", 12 * 32 + 1)


@pytest.mark.parametrize(
    ("run_chunk", "per_member"), [(1, True), (2, True), (3, False), (2, False), (2, "large"), (None, "large")]
)
def test_ensemble_equals_separate_runs(gen, monkeypatch, run_chunk, per_member):
    cfg = small_config(cql_lagrange=True)
    seeds = [3, 11, 5]
    if per_member == "large":
        large_passes_only(monkeypatch)
        per_member = None
    stacked = CQL(cfg, OBS, ACT, TASKS, n_runs=3, seeds=seeds, run_chunk=run_chunk, per_member=per_member)
    if per_member is None:
        assert stacked.per_member and stacked._per_member_pass(12 * 13, 32) and not stacked._per_member_pass(12, 32)
    singles = [CQL(cfg, OBS, ACT, TASKS, n_runs=1, seeds=[s], per_member=False) for s in seeds]
    for _ in range(4):
        batch = random_batch(gen, 3, 12)
        got = stacked.update(batch)
        for r, single in enumerate(singles):
            run_batch = Batch(**{n: getattr(batch, n)[r : r + 1] for n in Batch.__dataclass_fields__})
            want = single.update(run_batch)
            for key in got:
                torch.testing.assert_close(got[key][r : r + 1], want[key], rtol=1e-4, atol=1e-5)
    for r, single in enumerate(singles):
        for mine, theirs in zip(stacked.critic.parameters(), single.critic.parameters(), strict=True):
            torch.testing.assert_close(mine[r : r + 1], theirs, rtol=1e-4, atol=1e-5)
        for mine, theirs in zip(stacked.actor.parameters(), single.actor.parameters(), strict=True):
            torch.testing.assert_close(mine[r : r + 1], theirs, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("run_chunk", "per_member"), [(1, True), (3, False)])
def test_changing_one_runs_data_changes_only_that_run(gen, run_chunk, per_member):
    cfg = small_config()
    a = CQL(cfg, OBS, ACT, TASKS, n_runs=3, run_chunk=run_chunk, per_member=per_member)
    b = CQL(cfg, OBS, ACT, TASKS, n_runs=3, run_chunk=run_chunk, per_member=per_member)
    batch = random_batch(gen, 3, 12)
    other = Batch(**{n: getattr(batch, n).clone() for n in Batch.__dataclass_fields__})
    other.reward[1] += 1.0
    for _ in range(3):
        a.update(batch)
        b.update(other)
    for pa, pb in zip(a.critic.parameters(), b.critic.parameters(), strict=True):
        torch.testing.assert_close(pa[[0, 2]], pb[[0, 2]], rtol=0, atol=0)
        assert not torch.equal(pa[1], pb[1])


def test_run_state_dict_continues_like_the_ensemble(gen):
    cfg = small_config()
    stacked = CQL(cfg, OBS, ACT, TASKS, n_runs=3, seeds=[0, 1, 2])
    for _ in range(2):
        stacked.update(random_batch(gen, 3, 12))
    single = CQL(cfg, OBS, ACT, TASKS, n_runs=1, seeds=[9])
    single.load_state_dict(stacked.run_state_dict(1))
    batch = random_batch(gen, 3, 12)
    got = stacked.update(batch)
    want = single.update(Batch(**{n: getattr(batch, n)[1:2] for n in Batch.__dataclass_fields__}))
    torch.testing.assert_close(got["q_loss"][1:2], want["q_loss"], rtol=1e-5, atol=1e-6)
    obs, task = batch.obs[1:2], batch.task[1:2]
    torch.testing.assert_close(stacked.act(batch.obs, batch.task)[1:2], single.act(obs, task), rtol=1e-3, atol=1e-3)


def test_state_dict_round_trip_is_exact(gen, tmp_path):
    cfg = small_config()
    model = CQL(cfg, OBS, ACT, TASKS, n_runs=2)
    model.update(random_batch(gen, 2, 12))
    path = tmp_path / "state.pt"
    torch.save(model.state_dict(), path)
    clone = CQL(cfg, OBS, ACT, TASKS, n_runs=2, seeds=[7, 8])
    clone.load_state_dict(torch.load(path, weights_only=True))
    batch = random_batch(gen, 2, 12)
    first, second = model.update(batch), clone.update(batch)
    for key in first:
        torch.testing.assert_close(first[key], second[key], rtol=0, atol=0)


def test_critic_learns_terminal_rewards(gen):
    """Without CQL and with every row terminal, Q regresses onto the reward."""
    cfg = small_config(cql_alpha=0.0, critic_lr=3e-3)
    model = CQL(cfg, OBS, ACT, TASKS)
    batch = random_batch(gen, 1, 32)
    batch.terminal[:] = 1.0
    batch.weight[:] = 1.0
    batch.reward = batch.task.float() - 1.0  # -1, 0, 1 by task
    for _ in range(300):
        model.update(batch)
    q = model.q(batch.obs, batch.action, batch.task)
    torch.testing.assert_close(q, batch.reward, atol=0.1, rtol=0)


BF16_TOLERANCE = 0.02  # |Q_bf16 - Q_fp32| / (1 + |Q_fp32|) after 2000 updates (seen: 0.006)


def test_bf16_tracks_fp32(gen):
    """bf16 matmuls (fp32 weights, optimiser and losses) stay close to fp32 over 2000 updates."""
    batches = [random_batch(gen, 1, 24) for _ in range(2000)]
    probe = random_batch(gen, 1, 64)
    results = {}
    for precision in ("fp32", "bf16"):
        model = CQL(small_config(precision=precision, cql_alpha=1.0), OBS, ACT, TASKS, seeds=[4])
        trace = [model.update(b) for b in batches]
        results[precision] = (model.q(probe.obs, probe.action, probe.task), trace)
    q32, trace32 = results["fp32"]
    q16, trace16 = results["bf16"]
    assert torch.isfinite(q16).all()
    rel = ((q16 - q32).abs() / (1 + q32.abs())).max().item()
    assert rel < BF16_TOLERANCE
    for key in ("q_loss", "cql_gap", "q_mean"):
        last32 = torch.stack([t[key] for t in trace32[-50:]]).mean()
        last16 = torch.stack([t[key] for t in trace16[-50:]]).mean()
        assert abs(last16 - last32).item() < BF16_TOLERANCE * (1 + abs(last32).item()), key


def test_clip_targets_bounds_each_run():
    from train.cql import clip_targets

    y = torch.tensor([[-5.0, 0.5, 200.0], [-1.0, 3.0, 7.0]])
    out = clip_targets(y, torch.tensor([0.0, -2.0]), torch.tensor([100.0, 5.0]))
    assert torch.equal(out, torch.tensor([[0.0, 0.5, 100.0], [-1.0, 3.0, 5.0]]))
    assert clip_targets(y, None, None) is y
