"""Update throughput of the stacked multi-task CQL against a straightforward reference.

Full-size update (paper profile: 3x256 MLPs, 10 sampled actions, 3 tasks, 1024 rows per batch):

- ``reference``: separate ``nn.Sequential`` critics and targets, one call per critic and per
  action set, obs repeated for the sampled actions, three optimisers, a Python loop for the
  target update (the structure of the CQL reference code and its common ports), fp32;
- ``ours fp32`` and ``ours bf16`` (``train.cql.CQL``, R=1).

Then R=15 runs stacked in one ``CQL`` against 15 separate R=1 models updated one after the
other (paper batch of 3 x 128 rows), fp32 and bf16.

FLOPs are counted from shapes for the standard formulation of the update (dense matmuls only;
backward = 2x forward where weights get gradients, 1x where only inputs do). The peak is a
plain ``torch.mm`` of the largest critic layer's shape, measured in the same run.

Configurations are timed round-robin so that load from other processes hits them alike;
the table shows the median time per update (and the best).

    python benchmarks/bench_cql.py [--reps 5] [--ensemble-reps 2] [--threads N]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from train.config import make_config
from train.cql import CQL, Batch
from train.runtime import tune_allocator

OBS, ACT, TASKS, ROWS, HIDDEN, N_ACTIONS = 4, 2, 3, 1024, (256, 256, 256), 10


# --- reference ---------------------------------------------------------------------------------


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class ReferenceCQL:
    """CQL(H) written the way public single-file implementations usually are."""

    def __init__(self, obs_dim: int, act_dim: int, n_tasks: int, n: int, lr: float = 3e-4):
        dx = obs_dim + n_tasks
        self.n, self.act_dim, self.n_tasks = n, act_dim, n_tasks
        self.policy = mlp([dx, *HIDDEN, 2 * act_dim])
        self.qf1, self.qf2 = mlp([dx + act_dim, *HIDDEN, 1]), mlp([dx + act_dim, *HIDDEN, 1])
        self.tqf1, self.tqf2 = mlp([dx + act_dim, *HIDDEN, 1]), mlp([dx + act_dim, *HIDDEN, 1])
        self.tqf1.load_state_dict(self.qf1.state_dict())
        self.tqf2.load_state_dict(self.qf2.state_dict())
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=1e-4)
        self.qf_opt = torch.optim.Adam([*self.qf1.parameters(), *self.qf2.parameters()], lr=lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=1e-4)

    def sample(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.policy(x).chunk(2, -1)
        log_std = log_std.clamp(-20, 2)
        dist = torch.distributions.Normal(mean, log_std.exp())
        u = dist.rsample()
        a = torch.tanh(u)
        log_pi = dist.log_prob(u).sum(-1) - torch.log(1 - a.pow(2) + 1e-6).sum(-1)
        return a, log_pi

    def q_values(self, net: nn.Module, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return net(torch.cat([x, a], -1)).squeeze(-1)

    def update(self, b: Batch) -> None:
        obs, act, task = b.obs[0], b.action[0], b.task[0]
        onehot = F.one_hot(task, self.n_tasks).float()
        x, xn = torch.cat([obs, onehot], -1), torch.cat([b.next_obs[0], onehot], -1)
        rows, n = x.shape[0], self.n
        new_a, log_pi = self.sample(x)
        alpha_loss = -(self.log_alpha * (log_pi + -self.act_dim).detach()).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        alpha = self.log_alpha.exp().detach()
        q_new = torch.min(self.q_values(self.qf1, x, new_a), self.q_values(self.qf2, x, new_a))
        policy_loss = (alpha * log_pi - q_new).mean()
        q1, q2 = self.q_values(self.qf1, x, act), self.q_values(self.qf2, x, act)
        with torch.no_grad():
            next_a, _ = self.sample(xn)
            tq = torch.min(self.q_values(self.tqf1, xn, next_a), self.q_values(self.tqf2, xn, next_a))
            y = b.reward[0] + 0.99 * (1 - b.terminal[0]) * tq
        x_rep = x.unsqueeze(1).repeat(1, n, 1).view(rows * n, -1)
        xn_rep = xn.unsqueeze(1).repeat(1, n, 1).view(rows * n, -1)
        rand = torch.empty(rows * n, self.act_dim).uniform_(-1, 1)
        with torch.no_grad():
            cur_a, cur_lp = self.sample(x_rep)
            nxt_a, nxt_lp = self.sample(xn_rep)
        density = math.log(0.5**self.act_dim)
        loss = 0.0
        for net, q in ((self.qf1, q1), (self.qf2, q2)):
            q_rand = self.q_values(net, x_rep, rand).view(rows, n)
            q_cur = self.q_values(net, x_rep, cur_a).view(rows, n)
            q_nxt = self.q_values(net, x_rep, nxt_a).view(rows, n)
            cat = torch.cat([q_rand - density, q_nxt - nxt_lp.view(rows, n), q_cur - cur_lp.view(rows, n)], 1)
            cql = (torch.logsumexp(cat, 1).mean() - q.mean()) * 5.0
            loss = loss + F.mse_loss(q, y) + cql
        self.policy_opt.zero_grad()
        policy_loss.backward(retain_graph=True)
        self.policy_opt.step()
        self.qf_opt.zero_grad()
        loss.backward()
        self.qf_opt.step()
        with torch.no_grad():
            for net, target in ((self.qf1, self.tqf1), (self.qf2, self.tqf2)):
                for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                    tp.data.mul_(1 - 0.005).add_(0.005 * p.data)


# --- measurement -------------------------------------------------------------------------------


def make_batch(runs: int, rows: int, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(runs, rows, OBS, generator=g),
        action=torch.rand(runs, rows, ACT, generator=g) * 2 - 1,
        reward=(torch.rand(runs, rows, generator=g) < 0.1).float(),
        next_obs=torch.randn(runs, rows, OBS, generator=g),
        terminal=torch.zeros(runs, rows),
        weight=torch.ones(runs, rows),
        task=torch.randint(0, TASKS, (runs, rows), generator=g),
    )


def update_flops(rows: int, n: int = N_ACTIONS, runs: int = 1) -> float:
    """Dense matmul FLOPs of one update of the standard formulation."""
    dx = OBS + TASKS
    critic = sum(2 * a * b for a, b in zip([dx + ACT, *HIDDEN], [*HIDDEN, 1], strict=True))
    actor = sum(2 * a * b for a, b in zip([dx, *HIDDEN], [*HIDDEN, 2 * ACT], strict=True))
    with_weight_grads = rows * (1 + 3 * n)  # data + sampled actions: fwd + 2x bwd
    input_grads_only = rows  # policy objective through frozen critics: fwd + 1x bwd
    target = rows  # forward only
    twins = 2 * critic * (3 * with_weight_grads + 2 * input_grads_only + target)
    policy = actor * (3 * rows + rows)  # s with gradients, s' forward only
    return runs * float(twins + policy)


def matmul_case(dtype: torch.dtype, rows: int = ROWS * (1 + 3 * N_ACTIONS)):
    """A plain mm of the largest critic layer's shape, repeated 10 times, and its FLOPs."""
    a, w = torch.randn(rows, 256, dtype=dtype), torch.randn(256, 256, dtype=dtype)
    return (lambda: [torch.mm(a, w) for _ in range(10)]), 10 * 2 * rows * 256 * 256


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def round_robin(cases: dict[str, Callable[[], None]], reps: int) -> dict[str, list[float]]:
    for fn in cases.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(reps):
        for name, fn in cases.items():
            times[name].append(_timed(fn))
    return times


def ours(precision: str, runs: int, rows: int) -> Callable[[], None]:
    cfg = make_config("paper", precision=precision, n_sampled_actions=N_ACTIONS)
    model = CQL(cfg, OBS, ACT, TASKS, n_runs=runs, seeds=list(range(runs)))
    batch = make_batch(runs, rows)
    return lambda: model.update(batch)


def sequential(precision: str, runs: int, rows: int) -> Callable[[], None]:
    steps = [ours(precision, 1, rows) for _ in range(runs)]
    return lambda: [step() for step in steps] and None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--ensemble-reps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # every case (baselines included) runs under the allocator settings CQL applies on CPU
    print(f"allocator tuned: {tune_allocator()}")
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {args.threads} threads, batch {ROWS}, 3x256, n={N_ACTIONS}")
    mm32, mm_flops = matmul_case(torch.float32)
    mm16, _ = matmul_case(torch.bfloat16)
    flops = update_flops(ROWS)
    print(f"FLOPs per update: {flops / 1e9:.1f} GFLOP")

    ref_model, ref_batch = ReferenceCQL(OBS, ACT, TASKS, N_ACTIONS), make_batch(1, ROWS)
    cases = {
        "reference fp32": lambda: ref_model.update(ref_batch),
        "ours fp32": ours("fp32", 1, ROWS),
        "ours bf16": ours("bf16", 1, ROWS),
        "peak fp32": lambda: mm32(),
        "peak bf16": lambda: mm16(),
    }
    times = round_robin(cases, args.reps)
    peaks = {p: mm_flops / statistics.median(times.pop(f"peak {p}")) for p in ("fp32", "bf16")}
    for p, v in peaks.items():
        print(f"matmul peak {p}: {v / 1e9:.0f} GFLOP/s (mm {ROWS * 31}x256 @ 256x256, same load)")
    ref_median = statistics.median(times["reference fp32"])
    print(f"\n{'case':16} {'ms/update':>10} {'best':>8} {'upd/s':>7} {'vs ref':>7} {'% peak':>7}")
    for name, ts in times.items():
        med, precision = statistics.median(ts), name.split()[-1]
        frac = flops / med / peaks[precision]
        print(
            f"{name:16} {med * 1e3:10.1f} {min(ts) * 1e3:8.1f} {1 / med:7.2f} "
            f"{ref_median / med:6.2f}x {100 * frac:6.1f}%"
        )

    runs, rows = 15, 3 * 128
    print(f"\nR={runs} runs, batch {rows} per run (3 tasks x 128)")
    cases = {}
    for precision in ("fp32", "bf16"):
        cases[f"stacked {precision}"] = ours(precision, runs, rows)
        cases[f"sequential {precision}"] = sequential(precision, runs, rows)
    times = round_robin(cases, args.ensemble_reps)
    for precision in ("fp32", "bf16"):
        stacked = statistics.median(times[f"stacked {precision}"])
        seq = statistics.median(times[f"sequential {precision}"])
        frac = update_flops(rows, runs=runs) / stacked / peaks[precision]
        print(
            f"{precision}: stacked {runs / stacked:6.1f} run-updates/s, sequential "
            f"{runs / seq:6.1f} run-updates/s, ratio {seq / stacked:.2f}x, "
            f"stacked at {100 * frac:.1f}% of peak"
        )


if __name__ == "__main__":
    main()
