r"""Multi-task TD3+BC (Fujimoto and Gu, 2021: "A Minimalist Approach to Offline Reinforcement
Learning") with row weights, on the same stacked networks as CQL.

Notation as in :mod:`train.algos.cql`: rows ``(s, a, r, s', d, w, i)``, ``x = [s, onehot(i)]``,
twin critics ``Q_1, Q_2`` with Polyak targets ``Qbar_k``. The actor is deterministic,
``pi(x) = tanh(mu(x))`` (the engine's actor also has a log-std head; TD3+BC never reads it), and
has a Polyak target ``pibar``. Every loss is a mean over the rows of one run, each row multiplied
by its weight ``w`` (the CUDS/CDS weight on shared rows).

Critics, by TD onto the target critics at a smoothed target action (``sigma = td3bc_policy_noise``,
``c = td3bc_noise_clip``, ``eps ~ N(0, I)``; ``y`` has no gradient)::

    a' = clip(pibar(x') + clip(sigma eps, -c, c), -1, 1)
    y = r + discount (1 - d) min_k Qbar_k(x', a')
    L_Q = mean_b  w * sum_k (Q_k(x, a) - y)^2

Actor, every ``td3bc_policy_delay``-th update (``alpha = td3bc_alpha``; the first critic, as in
the paper; ``lambda`` has no gradient, the critic's weights are detached)::

    a~ = pi(x),   lambda = alpha / mean_b |Q_1(x, a~)|
    L_pi = -mean_b  w * lambda * Q_1(x, a~)  +  mean_b  w * mean_j (a~_j - a_j)^2

The targets (``Qbar`` and ``pibar``, rate ``polyak``) move on the same updates as the actor.
On the other updates the actor has no gradient (its loss is only logged), so Adam leaves it and
its moments untouched.
For CUDS the exported critic is ``min_k Q_k``, as for every algorithm.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import torch
from pydantic import Field
from torch import Tensor

from train.algos.base import Algorithm
from train.losses import Batch, q_loss, td_target
from train.settings import BaseConfig

if TYPE_CHECKING:
    from train.agent import Agent

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # unused by TD3+BC (a deterministic actor); the engine asks


class TD3BCConfig(BaseConfig):
    """TD3+BC's section (the paper's values as defaults)."""

    td3bc_alpha: float = Field(2.5, gt=0.0)
    """TD3+BC: ``alpha`` of ``lambda = alpha / mean|Q|``, the weight of Q against behaviour cloning."""
    td3bc_policy_noise: float = Field(0.2, ge=0.0)
    """TD3+BC: std ``sigma`` of the target policy smoothing noise (actions in [-1, 1])."""
    td3bc_noise_clip: float = Field(0.5, ge=0.0)
    """TD3+BC: clip ``c`` of the smoothing noise."""
    td3bc_policy_delay: int = Field(2, ge=1)
    """TD3+BC: the actor and the targets are updated every this many critic updates."""


def settings(agent: Agent) -> TD3BCConfig:
    """The agent's config, typed as TD3+BC's section (it holds every registered section)."""
    return cast(TD3BCConfig, agent.cfg)


def smoothed_actions(target_actions: Tensor, normals: Tensor, sigma: float, clip: float) -> Tensor:
    """``clip(pibar(x') + clip(sigma eps, -c, c), -1, 1)`` (R, B, da)."""
    return (target_actions + (sigma * normals).clamp(-clip, clip)).clamp(-1.0, 1.0)


def actor_loss(q_pi: Tensor, actions: Tensor, data_actions: Tensor, weights: Tensor, alpha: float) -> Tensor:
    """``-mean_b w lambda Q_1(x, a~) + mean_b w mean_j (a~_j - a_j)^2``, (R,).

    Args:
        q_pi: (R, B) the first critic at ``a~`` (critic weights detached).
        actions: (R, B, da) ``a~ = pi(x)``.
        data_actions: (R, B, da) the batch's actions.
        weights: (R, B) row weights.
        alpha: TD3+BC's ``alpha``.
    """
    lam = alpha / q_pi.detach().abs().mean(-1, keepdim=True).clamp(min=1e-6)
    bc = (actions - data_actions).square().mean(-1)
    return (weights * (bc - lam * q_pi)).mean(-1)


def noise(agent: Agent, rows: int) -> tuple[Tensor]:
    """Standard normals of the target policy smoothing, (R, B, da), from each run's own generator."""
    return (torch.stack([torch.randn((rows, agent.act_dim), generator=g, device=agent.device)
                         for g in agent.generators]),)  # fmt: skip


def losses(agent: Agent, batch: Batch, draws: tuple[Tensor, ...]) -> tuple[Tensor, dict[str, Tensor]]:
    """Summed TD3+BC loss of every run (scalar, for backward) and per-run metrics (R,)."""
    cfg = settings(agent)
    x, xn = agent.states(batch.obs, batch.task), agent.states(batch.next_obs, batch.task)
    with torch.no_grad():
        mean_next, _ = agent.policy(xn, LOG_STD_MIN, LOG_STD_MAX, target=True)
        a_next = smoothed_actions(torch.tanh(mean_next), draws[0], cfg.td3bc_policy_noise, cfg.td3bc_noise_clip)
        q_next = agent.critic_q(xn, a_next.unsqueeze(2), target=True).amin(1)[..., 0]
        y = agent.clip(td_target(batch.reward, batch.terminal, q_next, cfg.discount))
    q_data = agent.critic_q(x, batch.action.unsqueeze(2))[..., 0]  # (R, 2, B)
    loss = q_loss(q_data, y, batch.weight)
    metrics = {"q_loss": loss, "q_mean": q_data.mean((1, 2)), "q_target_mean": y.mean(-1)}
    # The actor's loss is computed on every update, so its metrics average over all of them; it
    # enters the backward pass only on the delayed updates.
    mean, _ = agent.policy(x, LOG_STD_MIN, LOG_STD_MAX)
    a_pi = torch.tanh(mean)
    q_pi = agent.critic_q(x, a_pi.unsqueeze(2), detach=True)[:, 0, :, 0]  # (R, B)
    loss_pi = actor_loss(q_pi, a_pi, batch.action, batch.weight, cfg.td3bc_alpha)
    if agent.moves_targets:  # every td3bc_policy_delay-th update (the record's updates_targets)
        loss = loss + loss_pi
    metrics |= {"policy_loss": loss_pi, "bc_mse": (a_pi - batch.action).square().mean((-2, -1))}
    return loss.sum(), {k: v.detach() for k, v in metrics.items()}


def sample(mean: Tensor, log_std: Tensor, normals: Tensor) -> Tensor:
    """The deterministic action: TD3+BC has no stochastic policy (it explores only offline)."""
    return torch.tanh(mean)


ALGORITHM = Algorithm(
    name="td3bc",
    summary="TD3+BC: a deterministic actor maximising normalised Q plus behaviour cloning",
    settings=TD3BCConfig,
    losses=losses,
    noise=noise,
    sample=sample,
    log_std_range=(LOG_STD_MIN, LOG_STD_MAX),
    sampled_actions=lambda cfg: 2,  # the target's smoothed action and the actor's
    actor_target=True,
    updates_targets=lambda cfg, step: step % cfg.td3bc_policy_delay == 0,
)
