r"""Multi-task IQL (Kostrikov, Nair and Levine, 2022: "Offline Reinforcement Learning with
Implicit Q-Learning") with row weights, on the same stacked networks as CQL.

Notation as in :mod:`train.algos.cql`: rows ``(s, a, r, s', d, w, i)``, ``x = [s, onehot(i)]``, twin
critics ``Q_k`` with Polyak targets ``Qbar_k``, and a value network ``V``. Every loss is a mean
over the rows of one run, each row multiplied by its weight ``w`` (the CUDS/CDS weight on
shared rows), so weights change IQL's losses as they change CQL's.

Value, by expectile regression onto the target critics (``tau = iql_expectile``)::

    u = min_k Qbar_k(x, a) - V(x)
    L_V = mean_b  w * |tau - 1(u < 0)| * u^2

Critics, by TD onto the value of the next state (no action is ever sampled)::

    y = r + discount (1 - d) V(x')                (y has no gradient)
    L_Q = mean_b  w * sum_k (Q_k(x, a) - y)^2

Actor (``iql_actor``). ``awr``, the reference's: advantage-weighted regression
(``beta = iql_temperature``, clip ``iql_max_weight``)::

    A = min_k Qbar_k(x, a) - V(x)                 (no gradient)
    L_pi = -mean_b  w * min(exp(beta A), max_weight) * log pi(a|x)

With flat weights (``beta A`` near 0) this is behaviour cloning of the whole batch, shared rows
included: under UDS a task's actor then imitates the other tasks' actions. ``qmax`` extracts the
policy by maximising Q instead, as the paper's CQL actor does, with a behaviour-cloning term on
the task's own rows only (TD3+BC's form, Fujimoto and Gu 2021, with ``lambda`` normalised by the
batch's mean ``|Q|`` so ``alpha = iql_qmax_alpha`` is scale-free)::

    a~ = tanh(mu(x)),   lambda = alpha / mean_b |Q(x, a~)|   (no gradient)
    L_pi = -mean_b  w * lambda * min_k Q_k(x, a~)  +  mean_{b own} w * |a~ - a|^2

A shared row then shapes the actor only through the critic at its state, never by its action;
the BC term keeps the actor near the task's own actions, where IQL's in-sample critic is
trained (IQL's Q is never fitted at other actions, so an unregularised maximum would chase its
extrapolation errors; CQL's penalty plays that part for the paper's actor).

The actor is a Gaussian with mean ``tanh(mu(x))`` and log-std ``clip(sigma(x), -5, 2)`` (the
reference's deterministic action is its mean, as here). For CUDS the exported critic is
``min_k Q_k``: the conservatism CUDS relies on then comes from in-sample learning (Q is never
queried at actions outside the data during training), not from a CQL penalty.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, cast

import torch
from pydantic import Field
from torch import Tensor

from train.algos.base import Algorithm
from train.losses import Batch, gaussian_log_prob, imitation_diagnostics, q_loss, td_target
from train.settings import BaseConfig

if TYPE_CHECKING:
    from train.agent import Agent

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class IQLConfig(BaseConfig):
    """IQL's section."""

    iql_expectile: float = Field(0.7, gt=0.0, lt=1.0)
    """IQL: expectile ``tau`` of the value loss (reference: 0.7 locomotion, 0.9 AntMaze)."""
    iql_temperature: float = Field(3.0, gt=0.0)
    """IQL: inverse temperature ``beta`` of advantage-weighted regression (reference: 3.0; 10.0 AntMaze)."""
    iql_max_weight: float = Field(100.0, gt=0.0)
    """IQL: clip of ``exp(beta * advantage)`` (reference: 100)."""
    iql_actor: Literal["awr", "qmax"] = "awr"
    """IQL: policy extraction, ``awr`` (the reference's advantage-weighted regression: imitates every
    batch row, shared ones included, in proportion to its weight) or ``qmax`` (maximise the learned Q
    at the batch's states with a behaviour-cloning term on the task's own rows only; ``train.algos.iql``)."""
    iql_qmax_alpha: float = Field(2.5, gt=0.0)
    """IQL ``qmax``: ``alpha`` of ``lambda = alpha / mean|Q|`` (TD3+BC's 2.5)."""


def expectile_loss(diff: Tensor, expectile: float, weights: Tensor) -> Tensor:
    """``mean_b w_b |tau - 1(u_b < 0)| u_b^2`` for ``diff = u`` (R, B); returns (R,)."""
    scale = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weights * scale * diff.square()).mean(-1)


def advantage_weights(advantages: Tensor, temperature: float, max_weight: float) -> Tensor:
    """``min(exp(beta A), max_weight)`` (R, B), without gradient."""
    return torch.exp(temperature * advantages.detach()).clamp(max=max_weight)


def awr_loss(log_prob: Tensor, adv_weights: Tensor, weights: Tensor) -> Tensor:
    """Advantage-weighted regression ``-mean_b w_b a_b log pi(a_b|x_b)``, (R,)."""
    return -(weights * adv_weights * log_prob).mean(-1)


def qmax_loss(agent: Agent, x: Tensor, batch: Batch, alpha: float) -> tuple[Tensor, Tensor]:
    """The ``qmax`` actor loss (R,) and each row's weight in its BC term (R, B)."""
    mean, _ = agent.policy(x, LOG_STD_MIN, LOG_STD_MAX)
    action = torch.tanh(mean)
    q_pi = agent.critic_q(x, action.unsqueeze(2), detach=True).amin(1)[..., 0]  # (R, B)
    lam = alpha / q_pi.detach().abs().mean(-1, keepdim=True).clamp(min=1e-6)
    own = batch.weight if batch.shared is None else batch.weight * (1.0 - batch.shared)
    bc = (action - batch.action).square().sum(-1)  # (R, B)
    loss = -(batch.weight * lam * q_pi).mean(-1) + (own * bc).sum(-1) / own.sum(-1).clamp(min=1e-6)
    return loss, own


def noise(agent: Agent, rows: int) -> tuple[Tensor, ...]:
    """IQL samples no actions during training."""
    return ()


def losses(agent: Agent, batch: Batch, draws: tuple[Tensor, ...]) -> tuple[Tensor, dict[str, Tensor]]:
    """Summed IQL loss of every run (scalar, for backward) and per-run metrics (R,)."""
    cfg = cast(IQLConfig, agent.cfg)
    x, xn = agent.states(batch.obs, batch.task), agent.states(batch.next_obs, batch.task)
    data_action = batch.action.unsqueeze(2)
    with torch.no_grad():
        q_target = agent.critic_q(x, data_action, target=True).amin(1)[..., 0]  # (R, B)
        y = agent.clip(td_target(batch.reward, batch.terminal, agent.value(xn), cfg.discount))
    v = agent.value(x)
    loss_v = expectile_loss(q_target - v, cfg.iql_expectile, batch.weight)
    q_data = agent.critic_q(x, data_action)[..., 0]  # (R, 2, B)
    loss_q = q_loss(q_data, y, batch.weight)
    adv = q_target - v.detach()
    adv_w = advantage_weights(adv, cfg.iql_temperature, cfg.iql_max_weight)
    if cfg.iql_actor == "qmax":
        loss_pi, imitation = qmax_loss(agent, x, batch, cfg.iql_qmax_alpha)
    else:
        mean, log_std = agent.policy(x, LOG_STD_MIN, LOG_STD_MAX)
        log_prob = gaussian_log_prob(torch.tanh(mean), log_std, batch.action)
        loss_pi = awr_loss(log_prob, adv_w, batch.weight)
        imitation = batch.weight * adv_w
    metrics = {
        "q_loss": loss_q,
        "value_loss": loss_v,
        "policy_loss": loss_pi,
        "q_mean": q_data.mean((1, 2)),
        "v_mean": v.detach().mean(-1),
        "q_target_mean": y.mean(-1),
        "advantage_mean": adv.mean(-1),
        "adv_weight_mean": adv_w.mean(-1),
        **imitation_diagnostics(adv_w, imitation.detach(), batch.shared),
    }
    return (loss_v + loss_q + loss_pi).sum(), {k: v.detach() for k, v in metrics.items()}


def sample(mean: Tensor, log_std: Tensor, normals: Tensor) -> Tensor:
    """The reference's Gaussian around ``tanh(mean)``, clipped to the action box."""
    return (torch.tanh(mean) + log_std.exp() * normals).clamp(-1.0, 1.0)


ALGORITHM = Algorithm(
    name="iql",
    summary="IQL: in-sample expectile value, no sampled actions; AWR or Q-max actor",
    settings=IQLConfig,
    losses=losses,
    noise=noise,
    sample=sample,
    log_std_range=(LOG_STD_MIN, LOG_STD_MAX),
    sampled_actions=lambda cfg: 0,
    value_net=True,
)
