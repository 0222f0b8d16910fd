r"""Multi-task CQL(H) with row weights, following the CQL reference implementation.

Notation: a batch holds rows ``(s, a, r, s', d, w, i)``: state, action, reward after
``reward_scale * r + reward_bias``, next state, terminal, row weight and task index. States are
fed to every network as ``x = [s, onehot(i)]``. Two critics ``Q_1, Q_2`` with Polyak targets
``Qbar_k``; a tanh-Gaussian actor ``pi(a|x)``; entropy temperature ``alpha``. All means are over
the rows of one run; losses of different runs are summed, never averaged, so stacked runs stay
independent.

TD loss (``y`` has no gradient)::

    a' ~ pi(.|x'),  y = r + discount (1 - d) (min_k Qbar_k(x', a') [- alpha log pi(a'|x')])
    L_td = mean_b  w * sum_k (Q_k(x, a) - y)^2

CQL(H) penalty with the importance-sampled log-sum-exp over ``3 n`` actions per row: ``n``
uniform actions (density ``2^-act_dim``), ``n`` from ``pi(.|x)`` and ``n`` from ``pi(.|x')``
(densities ``pi``, detached), all evaluated at ``x``; ``T`` is the temperature::

    gap_k = mean_b  w * ( T * logsumexp_j [(Q_k(x, a_j) - log rho(a_j)) / T] - Q_k(x, a) )
    L_cql = cql_alpha * sum_k gap_k                                   (cql_lagrange = False)
    L_cql = alpha' * cql_alpha * sum_k (gap_k - target_action_gap)    (cql_lagrange = True)
    L_alpha' = -alpha' * cql_alpha * mean_k (gap_k - target_action_gap)   (gap detached)

Actor and temperature (``a~ ~ pi(.|x)`` reparameterised, critics detached)::

    L_pi = mean_b  w * (alpha * log pi(a~|x) - min_k Q_k(x, a~))
    L_alpha = -mean_b  log_alpha * (log pi(a~|x) + target_entropy)     (log pi detached)

Weights: shared rows carry the CUDS/CDS weight; own rows carry weight 1, except that with
probability ``weight_own_prob`` an own row uses its stored weight too (the paper's AntMaze
variant).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple, cast

import torch
from pydantic import Field
from torch import Tensor

from train.algos.base import Algorithm, Scalar
from train.losses import Batch, q_loss, squashed_sample, td_target
from train.settings import BaseConfig

if TYPE_CHECKING:
    from train.agent import Agent

ALPHA_PRIME_MAX = 1e6
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class CQLConfig(BaseConfig):
    """CQL's section (RCE's too: its classifier carries the same penalty and actor)."""

    alpha_lr: float = Field(1e-4, gt=0.0)
    """CQL: Adam learning rate of the entropy temperature (the Lagrange multiplier uses critic_lr)."""
    auto_entropy: bool = True
    """CQL: tune ``alpha`` towards ``target_entropy``; when False ``alpha`` stays at ``init_alpha``."""
    init_alpha: float = Field(1.0, gt=0.0)
    """CQL: initial entropy temperature."""
    target_entropy: float | None = None
    """CQL: entropy target; None means ``-act_dim``."""
    backup_entropy: bool = False
    """CQL: subtract ``alpha log pi(a'|x')`` in the TD target (off in the CQL/CORL defaults)."""
    n_sampled_actions: int = Field(10, ge=1)
    """CQL: ``n``, actions per row from each of uniform, ``pi(.|s)`` and ``pi(.|s')``."""
    cql_alpha: float = Field(5.0, ge=0.0)
    """CQL: weight of the penalty (CQL paper: 5.0 for AntMaze-like sparse tasks)."""
    cql_temperature: float = Field(1.0, gt=0.0)
    """CQL: temperature ``T`` of the log-sum-exp."""
    cql_lagrange: bool = False
    """CQL: tune a multiplier ``alpha'`` so the gap is pushed to ``target_action_gap``."""
    target_action_gap: float = 5.0
    """CQL: gap threshold of the Lagrange variant (CQL paper: 5.0 for AntMaze)."""


def settings(agent: Agent) -> CQLConfig:
    """The agent's config, typed as CQL's section (it holds every registered section)."""
    return cast(CQLConfig, agent.cfg)


def target_entropy(agent: Agent) -> float:
    """``target_entropy``, or ``-act_dim`` when it is None."""
    value = settings(agent).target_entropy
    return float(value) if value is not None else -float(agent.act_dim)


def cql_penalty(
    q_samples: Tensor,  # (R, 2, B, S) Q at (s, a_j) for the sampled actions
    log_densities: Tensor,  # (R, B, S) log proposal density of each sampled action
    q_data: Tensor,  # (R, 2, B)
    weights: Tensor,  # (R, B)
    temperature: float,
) -> Tensor:
    """Weighted CQL(H) gap per twin: ``mean_b w_b (T lse_j((Q_kj - log rho_j)/T) - Q_k)``, (R, 2)."""
    scores = (q_samples - log_densities[:, None]) / temperature
    lse = temperature * torch.logsumexp(scores, dim=-1)  # (R, 2, B)
    return (weights[:, None] * (lse - q_data)).mean(-1)


def conservative_loss(gaps: Tensor, cql_alpha: float, alpha_prime: Tensor | None, target_action_gap: float) -> Tensor:
    """CQL term added to the critic loss, (R,): fixed weight, or Lagrange-weighted (alpha' (R,) detached)."""
    if alpha_prime is None:
        return cql_alpha * gaps.sum(-1)
    return (alpha_prime[:, None] * cql_alpha * (gaps - target_action_gap)).sum(-1)


def alpha_prime_loss(log_alpha_prime: Tensor, gaps: Tensor, cql_alpha: float, target_action_gap: float) -> Tensor:
    """Lagrange multiplier loss ``-alpha' cql_alpha mean_k (gap_k - tau)``, (R,); gaps (R, 2) detached."""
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


def noise(agent: Agent, rows: int) -> tuple[Tensor, Tensor]:
    """Per-run draws from each run's own generator: normals (R, 2, B, 1+n, da), uniform actions (R, B, n, da)."""
    n, da, dev = settings(agent).n_sampled_actions, agent.act_dim, agent.device
    normals = [torch.randn((2, rows, 1 + n, da), generator=g, device=dev) for g in agent.generators]
    uniforms = [torch.rand((rows, n, da), generator=g, device=dev) for g in agent.generators]
    return torch.stack(normals), torch.stack(uniforms) * 2.0 - 1.0


class ActorStep(NamedTuple):
    """What CQL and RCE share before their critic losses: the actor at ``x`` and ``x'`` and the
    target critics' min over twins at ``a' ~ pi(.|x')`` (no gradient)."""

    x: Tensor  # (R, B, in) states with task one-hots
    alpha: Tensor  # (R,) entropy temperature, detached
    current: tuple[Tensor, Tensor]  # mean, log std of pi(.|x) (with gradient)
    following: tuple[Tensor, Tensor]  # mean, log std of pi(.|x') (no gradient)
    a_pi: Tensor  # (R, B, da) reparameterised a~ ~ pi(.|x)
    logp_pi: Tensor  # (R, B)
    next_value: Tensor  # (R, B) min_k Qbar_k(x', a')
    logp_next: Tensor  # (R, B) log pi(a'|x')


def actor_step(agent: Agent, batch: Batch, normals: Tensor) -> ActorStep:
    x, xn = agent.states(batch.obs, batch.task), agent.states(batch.next_obs, batch.task)
    alpha = agent.scalars["log_alpha"].exp().detach()
    mean, log_std = agent.policy(x, LOG_STD_MIN, LOG_STD_MAX)
    a_pi, logp_pi = squashed_sample(mean, log_std, normals[:, 0, :, 0])
    with torch.no_grad():
        mean_n, log_std_n = agent.policy(xn, LOG_STD_MIN, LOG_STD_MAX)
        a_next, logp_next = squashed_sample(mean_n, log_std_n, normals[:, 1, :, 0])
        next_value = agent.critic_q(xn, a_next.unsqueeze(2), target=True).amin(1).squeeze(-1)
    return ActorStep(x, alpha, (mean, log_std), (mean_n, log_std_n), a_pi, logp_pi, next_value, logp_next)


def proposals(agent: Agent, step: ActorStep, draws: tuple[Tensor, ...]) -> tuple[Tensor, Tensor]:
    """The 3n proposal actions per row (uniform, pi(.|x), pi(.|x')), (R, B, 3n, da), and their log
    densities (R, B, 3n), around the step's actor outputs (no gradient)."""
    normals, uniform = draws
    with torch.no_grad():
        (mean, log_std), (mean_n, log_std_n) = step.current, step.following
        a_cur, logp_cur = squashed_sample(mean.unsqueeze(2), log_std.unsqueeze(2), normals[:, 0, :, 1:])
        a_nxt, logp_nxt = squashed_sample(mean_n.unsqueeze(2), log_std_n.unsqueeze(2), normals[:, 1, :, 1:])
        log_uniform = torch.full_like(logp_cur, -agent.act_dim * math.log(2.0))
        return torch.cat([uniform, a_cur, a_nxt], dim=2), torch.cat([log_uniform, logp_cur, logp_nxt], dim=-1)


def conservative_term(agent: Agent, q_samples: Tensor, log_dens: Tensor, q_data: Tensor, weights: Tensor
                      ) -> tuple[Tensor, dict[str, Tensor]]:  # fmt: skip
    """The CQL term of the critic loss (plus the Lagrange multiplier's loss), (R,), and its metrics."""
    cfg = settings(agent)
    gaps = cql_penalty(q_samples, log_dens, q_data, weights, cfg.cql_temperature)
    log_alpha_prime = agent.scalars["log_alpha_prime"]
    alpha_prime = log_alpha_prime.exp().clamp(0.0, ALPHA_PRIME_MAX).detach() if cfg.cql_lagrange else None
    loss = conservative_loss(gaps, cfg.cql_alpha, alpha_prime, cfg.target_action_gap)
    metrics = {"cql_penalty": loss, "cql_gap": gaps.mean(-1)}
    if alpha_prime is not None:
        loss = loss + alpha_prime_loss(log_alpha_prime, gaps.detach(), cfg.cql_alpha, cfg.target_action_gap)
        metrics["alpha_prime"] = alpha_prime
    return loss, metrics


def actor_losses(agent: Agent, step: ActorStep, weights: Tensor, value: Callable[[Tensor], Tensor]
                 ) -> tuple[Tensor, dict[str, Tensor], Tensor]:  # fmt: skip
    """Actor and temperature losses, (R,), their metrics, and ``value`` of the detached critics'
    min at a~ (R, B), the quantity the actor maximises."""
    q_pi = value(agent.critic_q(step.x, step.a_pi.unsqueeze(2), detach=True).amin(1).squeeze(-1))
    loss_pi = policy_loss(step.logp_pi, q_pi, step.alpha, weights)
    loss_alpha = alpha_loss(agent.scalars["log_alpha"], step.logp_pi.detach(), target_entropy(agent))
    metrics = {"policy_loss": loss_pi, "alpha_loss": loss_alpha, "alpha": step.alpha,
               "entropy": -step.logp_pi.mean(-1)}  # fmt: skip
    return loss_pi + loss_alpha, metrics, q_pi


def losses(agent: Agent, batch: Batch, draws: tuple[Tensor, ...]) -> tuple[Tensor, dict[str, Tensor]]:
    """Summed CQL loss of every run (scalar, for backward) and per-run metrics (R,)."""
    cfg = settings(agent)
    step = actor_step(agent, batch, draws[0])
    with torch.no_grad():
        q_next = step.next_value
        if cfg.backup_entropy:
            q_next = q_next - step.alpha[:, None] * step.logp_next
        y = agent.clip(td_target(batch.reward, batch.terminal, q_next, cfg.discount))
    proposed, log_dens = proposals(agent, step, draws)
    q_all = agent.critic_q(step.x, torch.cat([batch.action.unsqueeze(2), proposed], dim=2))  # (R, 2, B, 1 + 3n)
    q_data = q_all[..., 0]
    loss_q = q_loss(q_data, y, batch.weight)
    loss_cql, cql_metrics = conservative_term(agent, q_all[..., 1:], log_dens, q_data, batch.weight)
    loss_actor, actor_metrics, _ = actor_losses(agent, step, batch.weight, lambda q: q)
    metrics = {"q_loss": loss_q, **cql_metrics, **actor_metrics, "q_mean": q_data.mean((1, 2)),
               "q_target_mean": y.mean(-1)}  # fmt: skip
    total = loss_q + loss_cql + loss_actor
    return total.sum(), {k: v.detach() for k, v in metrics.items()}


def sample(mean: Tensor, log_std: Tensor, normals: Tensor) -> Tensor:
    """The tanh-Gaussian's reparameterised sample."""
    return squashed_sample(mean, log_std, normals)[0]


# The entropy temperature (fixed unless auto_entropy) and the Lagrange multiplier (fixed unless cql_lagrange).
SCALARS = (
    Scalar("log_alpha", lambda cfg: math.log(cfg.init_alpha), lambda cfg: cfg.alpha_lr if cfg.auto_entropy else 0.0),
    Scalar("log_alpha_prime", lambda cfg: 0.0, lambda cfg: cfg.critic_lr if cfg.cql_lagrange else 0.0),
)

ALGORITHM = Algorithm(
    name="cql",
    summary="CQL(H), the paper's: a penalty on Q at sampled actions, SAC actor",
    settings=CQLConfig,
    losses=losses,
    noise=noise,
    sample=sample,
    log_std_range=(LOG_STD_MIN, LOG_STD_MAX),
    sampled_actions=lambda cfg: 3 * cfg.n_sampled_actions,
    scalars=SCALARS,
)
