"""Multi-task CQL(H) on stacked ensembles: one object trains R independent runs at once.

Every network is a stack: a linear layer holds weights shaped ``(R, K, in, out)`` (R runs,
K members: 1 for the actor, 2 for the twin critics). Runs never mix: each has its own
initialisation seed, its own noise generator, its own rows of every batch, and its losses are
summed over runs (Adam is elementwise, so one optimiser over stacked tensors is R independent
optimisers).

Batches are tensors shaped ``(R, B, ...)``. The critic sees the ``1 + 3n`` actions of a row::

    x = [s, onehot(task)]                 (R, B, obs_dim + n_tasks)
    h1[r, k, b, j] = relu([x[r, b], a[r, b, j]] @ W1[r, k] + b1[r, k])
    Q[r, k, b, j]  = MLP_rest(h1)          (R, 2, B, S)      S = actions per row

How the stacks are computed (one ``bmm`` per layer, or fused matmuls per member on CPU) is in
:mod:`train.networks`; on CPU, chunks of runs can also train on parallel threads.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from train.config import TrainConfig
from train.networks import (
    ALL,
    PER_MEMBER_MIN_ELEMENTS,
    StackedMLP,
    cast_layers,
    critic_values,
    run_layers,
)
from train.runtime import tune_allocator

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
# Runs per chunk on a CPU thread at most, with per-member passes: a chunk's small passes and
# losses are one op for all its runs, so fewer, larger chunks cost less Python per run (and
# less contention for the interpreter between threads), until activations outgrow the caches
# (benchmarks/bench_grid.py --chunks)
MAX_RUNS_PER_CHUNK = 4
ALPHA_PRIME_MAX = 1e6
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@dataclass
class Batch:
    """Rows of R runs. Shapes: ``(R, B, ...)`` (or ``(B, ...)`` before :meth:`stack`)."""

    obs: Tensor  # (R, B, obs_dim) float32
    action: Tensor  # (R, B, act_dim) float32
    reward: Tensor  # (R, B) float32, already scaled and shifted
    next_obs: Tensor  # (R, B, obs_dim) float32
    terminal: Tensor  # (R, B) float32 in {0, 1}
    weight: Tensor  # (R, B) float32 in [0, 1]
    task: Tensor  # (R, B) int64

    @staticmethod
    def stack(batches: Sequence[Batch]) -> Batch:
        """Stack per-run batches ``(B, ...)`` into one ``(R, B, ...)`` batch."""
        names = Batch.__dataclass_fields__
        return Batch(**{n: torch.stack([getattr(b, n) for b in batches]) for n in names})

    def select(self, runs: slice) -> Batch:
        """The rows of some runs (views)."""
        return Batch(**{n: getattr(self, n)[runs] for n in Batch.__dataclass_fields__})


@dataclass
class RunParams:
    """The trainable parameters of some runs (:meth:`CQL.run_params`)."""

    actor: list[tuple[Tensor, Tensor]]  # (weight (R, 1, in, out), bias (R, 1, out)) per layer
    critic: list[tuple[Tensor, Tensor]]  # (weight (R, 2, in, out), bias (R, 2, out)) per layer
    log_alpha: Tensor  # (R,)
    log_alpha_prime: Tensor  # (R,)
    tensors: list[Tensor]  # all of them, in the order of CQL._trainable()


# ---------------------------------------------------------------------------------------------
# Loss pieces: pure functions of tensors, one value per run.
# ---------------------------------------------------------------------------------------------


def td_target(
    rewards: Tensor,  # (R, B)
    terminals: Tensor,  # (R, B)
    next_q: Tensor,  # (R, B) min over target twins at (s', a')
    next_log_pi: Tensor,  # (R, B)
    alpha: Tensor,  # (R,)
    discount: float,
    backup_entropy: bool,
) -> Tensor:
    """``y = r + discount (1 - d) (min_k Qbar_k(s', a') [- alpha log pi(a'|s')])``, (R, B)."""
    value = next_q - alpha[:, None] * next_log_pi if backup_entropy else next_q
    return rewards + discount * (1.0 - terminals) * value


def clip_targets(targets: Tensor, low: Tensor | None, high: Tensor | None) -> Tensor:
    """Clamp (R, B) targets into per-run bounds ``low``/``high`` (R,); None leaves them as they are."""
    if low is None or high is None:
        return targets
    return torch.maximum(torch.minimum(targets, high[:, None]), low[:, None])


def q_loss(q_data: Tensor, targets: Tensor, weights: Tensor) -> Tensor:
    """Weighted TD loss ``mean_b w_b sum_k (Q_k - y_b)^2``.

    Args:
        q_data: (R, 2, B) twin Q-values of the data actions.
        targets: (R, B) TD targets (no gradient).
        weights: (R, B) row weights.

    Returns:
        (R,) loss per run.
    """
    errors = (q_data - targets[:, None]).square().sum(1)  # (R, B)
    return (weights * errors).mean(-1)


def cql_penalty(
    q_samples: Tensor,  # (R, 2, B, S) Q at (s, a_j) for the sampled actions
    log_densities: Tensor,  # (R, B, S) log proposal density of each sampled action
    q_data: Tensor,  # (R, 2, B)
    weights: Tensor,  # (R, B)
    temperature: float,
) -> Tensor:
    """Weighted CQL(H) gap per twin: ``mean_b w_b (T lse_j((Q_kj - log rho_j)/T) - Q_k)``.

    Returns:
        (R, 2) gap per run and twin (the importance-sampled log-sum-exp minus data Q).
    """
    scores = (q_samples - log_densities[:, None]) / temperature
    lse = temperature * torch.logsumexp(scores, dim=-1)  # (R, 2, B)
    return (weights[:, None] * (lse - q_data)).mean(-1)


def conservative_loss(
    gaps: Tensor,  # (R, 2)
    cql_alpha: float,
    alpha_prime: Tensor | None,  # (R,) Lagrange multiplier (no gradient), or None
    target_action_gap: float,
) -> Tensor:
    """CQL term added to the critic loss, (R,): fixed weight or Lagrange-weighted."""
    if alpha_prime is None:
        return cql_alpha * gaps.sum(-1)
    return (alpha_prime[:, None] * cql_alpha * (gaps - target_action_gap)).sum(-1)


def alpha_prime_loss(
    log_alpha_prime: Tensor,  # (R,)
    gaps: Tensor,  # (R, 2) detached
    cql_alpha: float,
    target_action_gap: float,
) -> Tensor:
    """Lagrange multiplier loss ``-alpha' cql_alpha mean_k (gap_k - tau)``, (R,)."""
    alpha_prime = log_alpha_prime.exp().clamp(0.0, ALPHA_PRIME_MAX)
    return -(alpha_prime * cql_alpha * (gaps - target_action_gap).mean(-1))


def policy_loss(log_pi: Tensor, q_pi: Tensor, alpha: Tensor, weights: Tensor) -> Tensor:
    """Weighted actor loss ``mean_b w_b (alpha log pi(a~|s) - min_k Q_k(s, a~))``, (R,).

    Args:
        log_pi: (R, B) log-density of the reparameterised action.
        q_pi: (R, B) min over twins at that action (critic weights detached).
        alpha: (R,) entropy temperature (detached).
        weights: (R, B) row weights.
    """
    return (weights * (alpha[:, None] * log_pi - q_pi)).mean(-1)


def alpha_loss(log_alpha: Tensor, log_pi: Tensor, target_entropy: float) -> Tensor:
    """Temperature loss ``-mean_b log_alpha (log pi + target_entropy)``, (R,); log_pi detached."""
    return -(log_alpha[:, None] * (log_pi + target_entropy)).mean(-1)


def squashed_sample(mean: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """Tanh-Gaussian reparameterised sample and its log-density (tanh Jacobian included).

    ``mean``/``log_std`` broadcast against ``noise`` (..., act_dim).
    Returns actions (..., act_dim) and log-densities (...).
    """
    pre = mean + log_std.exp() * noise
    gauss = (-0.5 * noise.square() - log_std - _HALF_LOG_2PI).sum(-1)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
    jacobian = (2.0 * (math.log(2.0) - pre - F.softplus(-2.0 * pre))).sum(-1)
    return torch.tanh(pre), gauss - jacobian


class CQL:
    """Multi-task CQL(H) for ``n_runs`` independent runs trained in lockstep.

    Args:
        cfg: trainer config (networks, learning rates, CQL settings, precision).
        obs_dim: observation size.
        act_dim: action size (actions live in [-1, 1]).
        n_tasks: number of tasks (one-hot appended to the state).
        n_runs: R, number of stacked runs.
        seeds: one seed per run (default ``cfg.seed + r``).
        device: torch device (default ``cfg.device``).
        run_chunk: runs per forward/backward pass inside :meth:`update` (same result, different
            speed). Default: all runs in one batched pass (``bmm`` over runs and members) on
            CUDA, and on CPU when a member's critic activations are small (under
            ``PER_MEMBER_MIN_ELEMENTS``: per-call overhead dominates there); otherwise on CPU
            (``per_member``) whole rounds of equal chunks, one chunk per thread, of at most
            ``MAX_RUNS_PER_CHUNK`` runs (15 runs on 2 threads: 4 chunks of 4, 4, 4 and 3).
        run_threads: CPU threads that work on different run chunks at the same time, each with
            ``torch.get_num_threads() // run_threads`` threads of its own (same result: runs are
            independent). Default: on CPU with several runs, one per torch thread (small layers
            scale better across runs than across the cores of one matmul); 1 elsewhere. Chunks
            left over after whole rounds of threads run last, each with all threads.
        per_member: run every member (run x twin) of the large passes (the critic over all
            sampled actions) as its own chain of matmuls instead of one ``bmm`` per layer over
            the chunk's members; passes with small activations take the ``bmm`` either way
            (default: see ``run_chunk``).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        obs_dim: int,
        act_dim: int,
        n_tasks: int,
        n_runs: int = 1,
        seeds: Sequence[int] | None = None,
        device: str | torch.device | None = None,
        run_chunk: int | None = None,
        run_threads: int | None = None,
        per_member: bool | None = None,
    ) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim, self.n_tasks, self.n_runs = obs_dim, act_dim, n_tasks, n_runs
        self.seeds = list(seeds) if seeds is not None else [cfg.seed + r for r in range(n_runs)]
        if len(self.seeds) != n_runs:
            raise ValueError(f"need {n_runs} seeds, got {len(self.seeds)}")
        self.device = torch.device(device if device is not None else cfg.device)
        if self.device.type == "cpu":
            tune_allocator()
        self.target_entropy = float(cfg.target_entropy) if cfg.target_entropy is not None else -float(act_dim)
        dx = obs_dim + n_tasks
        self.actor = StackedMLP(n_runs, 1, [dx, *cfg.actor_hidden, 2 * act_dim])
        self.critic = StackedMLP(n_runs, 2, [dx + act_dim, *cfg.critic_hidden, 1])
        self.target = StackedMLP(n_runs, 2, [dx + act_dim, *cfg.critic_hidden, 1])
        for r, seed in enumerate(self.seeds):
            gen = torch.Generator().manual_seed(seed)
            self.actor.reset_run(r, gen)
            self.critic.reset_run(r, gen)
        self.target.load_state_dict(self.critic.state_dict())
        self.target.requires_grad_(False)
        for module in (self.actor, self.critic, self.target):
            module.to(self.device)
        init = math.log(cfg.init_alpha)
        self.log_alpha = nn.Parameter(torch.full((n_runs,), init, device=self.device))
        self.log_alpha_prime = nn.Parameter(torch.zeros(n_runs, device=self.device))
        groups = [
            {"params": list(self.actor.parameters()), "lr": cfg.actor_lr},
            {"params": list(self.critic.parameters()), "lr": cfg.critic_lr},
            {"params": [self.log_alpha], "lr": cfg.alpha_lr if cfg.auto_entropy else 0.0},
            {"params": [self.log_alpha_prime], "lr": cfg.critic_lr if cfg.cql_lagrange else 0.0},
        ]
        self.optimizer = torch.optim.Adam(groups, fused=True)
        self.generators = [torch.Generator(self.device).manual_seed(_noise_seed(s)) for s in self.seeds]
        self.target_low: Tensor | None = None
        self.target_high: Tensor | None = None
        self.steps_done = 0
        per_row = 1 + 3 * cfg.n_sampled_actions
        elements = cfg.batch_per_task * n_tasks * per_row * max(cfg.critic_hidden, default=1)
        # passes with at least this many activation elements per member run member by member
        self._member_min: int | None
        if per_member is None:
            self._member_min = PER_MEMBER_MIN_ELEMENTS if self.device.type == "cpu" else None
        else:
            self._member_min = 0 if per_member else None
        self.per_member = self._member_min is not None and elements >= self._member_min
        threads = torch.get_num_threads()
        if run_threads is None:
            run_threads = threads if self.device.type == "cpu" else 1
        run_threads = max(1, run_threads)
        if run_chunk is None and self.per_member:
            # whole rounds of equal chunks, one per thread, of at most MAX_RUNS_PER_CHUNK runs
            rounds = -(-n_runs // (run_threads * MAX_RUNS_PER_CHUNK))
            run_chunk = -(-n_runs // (run_threads * rounds))
        self.run_chunk = max(1, min(run_chunk or n_runs, n_runs))
        n_chunks = -(-n_runs // self.run_chunk)
        self.run_threads = min(run_threads, n_chunks)
        self._pool: ThreadPoolExecutor | None = None
        self._grad_lock = threading.Lock()  # chunks on worker threads allocate shared grads
        if self.run_threads > 1:
            per_thread = max(1, threads // self.run_threads)
            self._pool = ThreadPoolExecutor(
                self.run_threads, "cql-runs", initializer=torch.set_num_threads, initargs=(per_thread,)
            )

    def set_target_bounds(self, low: Sequence[float], high: Sequence[float]) -> None:
        """Per-run bounds of the TD targets (``config.target_clip``), e.g. from the data's rewards."""
        self.target_low = torch.tensor(list(low), dtype=torch.float32, device=self.device)
        self.target_high = torch.tensor(list(high), dtype=torch.float32, device=self.device)

    # -- helpers -------------------------------------------------------------------------------

    def _autocast(self) -> contextlib.AbstractContextManager[None]:
        if self.cfg.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _states(self, obs: Tensor, task: Tensor) -> Tensor:
        onehot = F.one_hot(task, self.n_tasks).to(obs.dtype)
        return torch.cat([obs, onehot], dim=-1)

    def _per_member_pass(self, rows: int, width: int) -> bool:
        """Whether a pass over ``rows`` rows per member (x actions per row, for a critic) of
        ``width`` units runs member by member. By default on CPU only the passes with large
        activations do (the critic's over every sampled action); the rest (actor, target and
        policy-action critics: one action per row) take one ``bmm`` per layer over the chunk's
        runs. ``per_member=True``: every pass; False: none."""
        return self._member_min is not None and rows * width >= self._member_min

    def _compute_dtype(self) -> torch.dtype | None:
        """dtype of matmul operands (None: as stored, fp32)."""
        return torch.bfloat16 if self.cfg.precision == "bf16" else None

    def _policy(
        self, x: Tensor, runs: slice = ALL, layers: Sequence[tuple[Tensor, Tensor]] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Mean and clamped log-std, (R, N, act_dim) each, in fp32."""
        if layers is None:
            layers = cast_layers(self.actor.layers(runs=runs), self._compute_dtype())
        with self._autocast():
            out = run_layers(x, layers, self._per_member_pass(x.shape[1], layers[0][0].shape[-1]))
        mean, log_std = out.float().chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _q(
        self,
        net: StackedMLP,
        x: Tensor,
        actions: Tensor,
        detach: bool = False,
        runs: slice = ALL,
        layers: Sequence[tuple[Tensor, Tensor]] | None = None,
    ) -> Tensor:
        if layers is None:
            layers = cast_layers(net.layers(detach, runs), self._compute_dtype())
        with self._autocast():
            per_member = self._per_member_pass(actions.shape[1] * actions.shape[2], layers[0][0].shape[-1])
            q = critic_values(layers, x, actions, per_member)
        return q.float()

    def _noise(self, rows: int, runs: slice) -> tuple[Tensor, Tensor]:
        """Per-run draws: normals (R, 2, B, 1+n, da) and uniform actions (R, B, n, da)."""
        n, da = self.cfg.n_sampled_actions, self.act_dim
        normals, uniforms = [], []
        for gen in self.generators[runs]:
            normals.append(torch.randn((2, rows, 1 + n, da), generator=gen, device=self.device))
            uniforms.append(torch.rand((rows, n, da), generator=gen, device=self.device))
        return torch.stack(normals), torch.stack(uniforms) * 2.0 - 1.0

    # -- training --------------------------------------------------------------------------

    def _trainable(self) -> list[Tensor]:
        """The stacked parameters the optimiser updates, in a fixed order (see :class:`RunParams`)."""
        return [*self.actor.parameters(), *self.critic.parameters(), self.log_alpha, self.log_alpha_prime]

    def run_params(self, runs: slice = ALL, leaves: bool = False) -> RunParams:
        """The trainable parameters of some runs: slices of the stacked parameters (gradients flow
        into them), or with ``leaves`` detached views that are leaves of their own (gradients
        stay the size of the runs; :meth:`_backward` copies them into place)."""
        tensors = [p.detach()[runs].requires_grad_() if leaves else p[runs] for p in self._trainable()]
        n_actor, n_critic = len(self.actor.weights), len(self.critic.weights)
        actor, rest = tensors[: 2 * n_actor], tensors[2 * n_actor :]
        critic = rest[: 2 * n_critic]
        return RunParams(
            actor=list(zip(actor[:n_actor], actor[n_actor:], strict=True)),
            critic=list(zip(critic[:n_critic], critic[n_critic:], strict=True)),
            log_alpha=rest[-2],
            log_alpha_prime=rest[-1],
            tensors=tensors,
        )

    def losses(
        self, batch: Batch, runs: slice = ALL, params: RunParams | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Summed loss (scalar, for backward) and detached per-run metrics (R,).

        Args:
            batch: rows of the selected runs, (R_selected, B, ...).
            runs: which runs (a slice of range(n_runs)) the batch belongs to.
            params: those runs' :meth:`run_params` (default: slices of the stacked parameters).
        """
        cfg = self.cfg
        if params is None:
            params = self.run_params(runs)
        x, xn = self._states(batch.obs, batch.task), self._states(batch.next_obs, batch.task)
        normals, uniform = self._noise(batch.obs.shape[1], runs)
        log_alpha, log_alpha_prime = params.log_alpha, params.log_alpha_prime
        alpha = log_alpha.exp().detach()
        # bf16: every weight is cast once per pass here, not in every matmul call.
        dtype = self._compute_dtype()
        actor = cast_layers(params.actor, dtype)
        critic = cast_layers(params.critic, dtype)
        frozen_critic = [(w.detach(), b.detach()) for w, b in critic]

        mean, log_std = self._policy(x, runs, actor)
        a_pi, logp_pi = squashed_sample(mean, log_std, normals[:, 0, :, 0])
        with torch.no_grad():
            mean_n, log_std_n = self._policy(xn, runs, actor)
            a_next, logp_next = squashed_sample(mean_n, log_std_n, normals[:, 1, :, 0])
            q_next = self._q(self.target, xn, a_next.unsqueeze(2), runs=runs).amin(1).squeeze(-1)
            y = td_target(
                batch.reward,
                batch.terminal,
                q_next,
                logp_next,
                alpha,
                cfg.discount,
                cfg.backup_entropy,
            )
            if self.target_low is not None and self.target_high is not None:
                y = clip_targets(y, self.target_low[runs], self.target_high[runs])
            a_cur, logp_cur = squashed_sample(
                mean.detach().unsqueeze(2), log_std.detach().unsqueeze(2), normals[:, 0, :, 1:]
            )
            a_nxt, logp_nxt = squashed_sample(
                mean_n.unsqueeze(2), log_std_n.unsqueeze(2), normals[:, 1, :, 1:]
            )
            log_uniform = torch.full_like(logp_cur, -self.act_dim * math.log(2.0))
            log_dens = torch.cat([log_uniform, logp_cur, logp_nxt], dim=-1)  # (R, B, 3n)

        actions = torch.cat([batch.action.unsqueeze(2), uniform, a_cur, a_nxt], dim=2)
        q_all = self._q(self.critic, x, actions, runs=runs, layers=critic)  # (R, 2, B, 1 + 3n)
        q_data = q_all[..., 0]
        gaps = cql_penalty(q_all[..., 1:], log_dens, q_data, batch.weight, cfg.cql_temperature)
        loss_q = q_loss(q_data, y, batch.weight)
        alpha_prime = None
        if cfg.cql_lagrange:
            alpha_prime = log_alpha_prime.exp().clamp(0.0, ALPHA_PRIME_MAX).detach()
        loss_cql = conservative_loss(gaps, cfg.cql_alpha, alpha_prime, cfg.target_action_gap)

        q_pi = self._q(self.critic, x, a_pi.unsqueeze(2), True, runs, frozen_critic).amin(1).squeeze(-1)
        loss_pi = policy_loss(logp_pi, q_pi, alpha, batch.weight)
        loss_alpha = alpha_loss(log_alpha, logp_pi.detach(), self.target_entropy)
        total = loss_q + loss_cql + loss_pi + loss_alpha
        if cfg.cql_lagrange:
            total = total + alpha_prime_loss(
                log_alpha_prime, gaps.detach(), cfg.cql_alpha, cfg.target_action_gap
            )
        metrics = {
            "q_loss": loss_q,
            "cql_penalty": loss_cql,
            "cql_gap": gaps.mean(-1),
            "policy_loss": loss_pi,
            "alpha_loss": loss_alpha,
            "alpha": alpha,
            "q_mean": q_data.mean((1, 2)),
            "q_target_mean": y.mean(-1),
            "entropy": -logp_pi.mean(-1),
        }
        if alpha_prime is not None:
            metrics["alpha_prime"] = alpha_prime
        return total.sum(), {k: v.detach() for k, v in metrics.items()}

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One gradient step of every run on ``batch`` (R, B, ...); returns metrics (R,)."""
        self.optimizer.zero_grad(set_to_none=True)
        chunks = [
            slice(start, min(start + self.run_chunk, self.n_runs))
            for start in range(0, self.n_runs, self.run_chunk)
        ]
        if self._pool is None:
            parts = [self._backward(batch, runs) for runs in chunks]
        else:
            # Chunks that would leave threads idle at the end (5 chunks on 2 threads: the 5th)
            # run afterwards on this thread, with every core inside its matmuls instead.
            pooled = len(chunks) - len(chunks) % self.run_threads
            parts = list(self._pool.map(lambda runs: self._backward(batch, runs), chunks[:pooled]))
            parts += [self._backward(batch, runs) for runs in chunks[pooled:]]
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(
                list(self.target.parameters()), list(self.critic.parameters()), self.cfg.polyak
            )
        self.steps_done += 1
        return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    def _backward(self, batch: Batch, runs: slice) -> dict[str, Tensor]:
        """Losses and gradients of some runs, written into their slices of the parameters' grads.

        Runs are independent, so per-chunk backward passes (in any order, or at once on several
        threads) add up to one summed backward: a chunk's gradient is zero outside its own runs'
        slices. The chunk works on leaf views of its slices (:meth:`run_params`), so its
        gradients are the size of its runs, not of the whole stack (backward through a slice
        would fill and add full-size zero tensors for every chunk), and are copied into place.
        """
        params = self.run_params(runs, leaves=True)
        total, metrics = self.losses(batch.select(runs), runs, params)
        total.backward()
        whole = range(self.n_runs)[runs] == range(self.n_runs)
        with self._grad_lock:
            for p, leaf in zip(self._trainable(), params.tensors, strict=True):
                if leaf.grad is None:
                    continue
                if whole:
                    p.grad = leaf.grad
                    continue
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                p.grad[runs].copy_(leaf.grad)
        return metrics

    # -- inference -------------------------------------------------------------------------

    @torch.no_grad()
    def act(
        self, obs: Tensor, task: Tensor, deterministic: bool = True, runs: slice = ALL
    ) -> Tensor:
        """Actions for obs (R, N, obs_dim), task (R, N) int64 -> (R, N, act_dim) float32.

        ``runs`` selects the runs (R of them) that ``obs`` belongs to (default: all).
        """
        mean, log_std = self._policy(self._states(obs.float(), task), runs)
        if deterministic:
            return torch.tanh(mean)
        noise = torch.stack(
            [
                torch.randn(mean.shape[1:], generator=g, device=self.device)
                for g in self.generators[runs]
            ]
        )
        return squashed_sample(mean, log_std, noise)[0]

    @torch.no_grad()
    def q(self, obs: Tensor, action: Tensor, task: Tensor) -> Tensor:
        """Min over the twin critics: obs (R, N, obs_dim), action (R, N, act_dim) -> (R, N)."""
        x = self._states(obs.float(), task)
        return self._q(self.critic, x, action.float().unsqueeze(2)).amin(1).squeeze(-1)

    # -- state -----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, object]:
        """Tensors and plain containers only (loadable with ``weights_only=True``)."""
        return {
            "n_runs": self.n_runs,
            "seeds": list(self.seeds),
            "steps_done": self.steps_done,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target": self.target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "log_alpha_prime": self.log_alpha_prime.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "generators": [g.get_state() for g in self.generators],
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` (or a :meth:`run_state_dict` into an R=1 model)."""
        if state["n_runs"] != self.n_runs:
            raise ValueError(f"state has {state['n_runs']} runs, model has {self.n_runs}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
            self.log_alpha_prime.copy_(state["log_alpha_prime"])
        self.optimizer.load_state_dict(state["optimizer"])
        for gen, gen_state in zip(self.generators, state["generators"], strict=True):
            gen.set_state(gen_state.cpu())  # map_location may have moved it
        self.seeds = list(state["seeds"])
        self.steps_done = int(state["steps_done"])

    def run_state_dict(self, run: int) -> dict[str, object]:
        """The state of run ``run`` alone, shaped as an R=1 model's :meth:`state_dict`."""
        full = self.state_dict()

        def pick(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
            return {k: v[run : run + 1].clone() for k, v in tensors.items()}

        optim = full["optimizer"]
        assert isinstance(optim, dict)
        optim_state = {
            idx: {k: (v if k == "step" else v[run : run + 1].clone()) for k, v in s.items()}
            for idx, s in optim["state"].items()
        }
        return {
            **full,
            "n_runs": 1,
            "seeds": [self.seeds[run]],
            "actor": pick(self.actor.state_dict()),
            "critic": pick(self.critic.state_dict()),
            "target": pick(self.target.state_dict()),
            "log_alpha": self.log_alpha.detach()[run : run + 1].clone(),
            "log_alpha_prime": self.log_alpha_prime.detach()[run : run + 1].clone(),
            "optimizer": {"state": optim_state, "param_groups": optim["param_groups"]},
            "generators": [self.generators[run].get_state()],
        }

    def load_run_states(self, states: Sequence[dict]) -> None:
        """Restore each run from an R=1 :meth:`state_dict` (e.g. one :meth:`run_state_dict`
        per run); all runs must be at the same step."""
        if len(states) != self.n_runs:
            raise ValueError(f"need {self.n_runs} run states, got {len(states)}")
        if any(s["n_runs"] != 1 for s in states):
            raise ValueError("every run state must hold exactly one run")
        steps = {int(s["steps_done"]) for s in states}
        if len(steps) != 1:
            raise ValueError(f"run states are at different steps: {sorted(steps)}")

        def cat(dicts: Sequence[dict[str, Tensor]]) -> dict[str, Tensor]:
            return {k: torch.cat([d[k] for d in dicts]) for k in dicts[0]}

        optims = [s["optimizer"] for s in states]
        keys = {tuple(sorted(o["state"])) for o in optims}
        if len(keys) != 1:
            raise ValueError("run states have different optimiser states")
        optim_state = {}
        for idx in optims[0]["state"]:
            parts = [o["state"][idx] for o in optims]
            optim_state[idx] = {
                k: (v if k == "step" else torch.cat([p[k] for p in parts]))
                for k, v in parts[0].items()
            }
        self.load_state_dict(
            {
                "n_runs": self.n_runs,
                "seeds": [seed for s in states for seed in s["seeds"]],
                "steps_done": steps.pop(),
                "actor": cat([s["actor"] for s in states]),
                "critic": cat([s["critic"] for s in states]),
                "target": cat([s["target"] for s in states]),
                "log_alpha": torch.cat([s["log_alpha"] for s in states]),
                "log_alpha_prime": torch.cat([s["log_alpha_prime"] for s in states]),
                "optimizer": {"state": optim_state, "param_groups": optims[0]["param_groups"]},
                "generators": [g for s in states for g in s["generators"]],
            }
        )

    def critic_layers(self, run: int) -> Iterator[tuple[Tensor, Tensor]]:
        """(weight (2, in, out), bias (2, out)) of each critic layer of one run, on CPU fp32."""
        for w, b in self.critic.layers(detach=True):
            yield w[run].float().cpu().clone(), b[run].float().cpu().clone()


def _noise_seed(seed: int) -> int:
    """A seed for the action-noise stream, distinct from the initialisation stream."""
    return (seed * 1_000_003 + 12_345) % (2**63)
