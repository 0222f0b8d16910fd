"""Pieces the algorithms share: the batch, TD targets and their clipping, the weighted TD loss,
and the tanh-Gaussian sample. Every function is pure and returns one value per run (R,)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor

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
    shared: Tensor | None = None  # (R, B) float32, 1 on rows shared from another task

    @staticmethod
    def stack(batches: Sequence[Batch]) -> Batch:
        """Stack per-run batches ``(B, ...)`` into one ``(R, B, ...)`` batch."""
        def stacked(name: str) -> Tensor | None:
            values = [getattr(b, name) for b in batches]
            return None if any(v is None for v in values) else torch.stack(values)

        return Batch(**cast(dict[str, Any], {n: stacked(n) for n in Batch.__dataclass_fields__}))

    def map(self, fn: Callable[[Tensor], Tensor]) -> Batch:
        """A batch of ``fn`` applied to every field that is set (``shared`` may be None)."""
        fields = {n: None if (v := getattr(self, n)) is None else fn(v) for n in Batch.__dataclass_fields__}
        return Batch(**cast(dict[str, Any], fields))

    def select(self, runs: slice) -> Batch:
        """The rows of some runs (views)."""
        return self.map(lambda v: v[runs])


def td_target(
    rewards: Tensor,  # (R, B)
    terminals: Tensor,  # (R, B)
    next_value: Tensor,  # (R, B) e.g. min over target twins at (s', a'), or V(s')
    discount: float,
) -> Tensor:
    """``y = r + discount (1 - d) next_value``, (R, B)."""
    return rewards + discount * (1.0 - terminals) * next_value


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


def gaussian_log_prob(mean: Tensor, log_std: Tensor, actions: Tensor) -> Tensor:
    """Log-density of ``actions`` under a diagonal Gaussian, summed over the last axis."""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std - _HALF_LOG_2PI).sum(-1)


def imitation_diagnostics(adv_weights: Tensor, imitation: Tensor, shared: Tensor | None) -> dict[str, Tensor]:
    """How much an actor's imitation term discriminates, and how much of it is shared rows'.

    Args:
        adv_weights: (R, B) the advantage weights ``min(exp(beta A), max_weight)``.
        imitation: (R, B) each row's weight in the actor's imitation term (``w * adv_weight`` for
            advantage-weighted regression, 0 on the rows an actor does not imitate).
        shared: (R, B) 1 on shared rows (None: every row is the task's own).

    Returns:
        Per run (R,): ``adv_weight_{own,shared}_{mean,p90}`` (0 where a batch has no such rows);
        ``adv_weight_ess``, the effective sample size ``(sum a)^2 / sum a^2`` of the advantage
        weights as a fraction of the batch (1: flat weights, the critic ranks nothing);
        ``imitation_ess``, the same of the imitation weights ``m`` (1: every row counts alike,
        i.e. cloning);
        ``actor_shared_share``, the shared rows' part ``sum_shared m / sum m`` of the imitation.
    """
    shared = torch.zeros_like(adv_weights) if shared is None else shared
    out: dict[str, Tensor] = {}
    for name, mask in (("own", shared < 0.5), ("shared", shared >= 0.5)):
        masked = torch.where(mask, adv_weights, torch.full_like(adv_weights, float("nan")))
        count = mask.sum(-1)
        out[f"adv_weight_{name}_mean"] = torch.where(
            count > 0, masked.nansum(-1) / count.clamp(min=1), torch.zeros_like(count, dtype=adv_weights.dtype))
        out[f"adv_weight_{name}_p90"] = torch.nan_to_num(torch.nanquantile(masked, 0.9, dim=-1), nan=0.0)
    out["adv_weight_ess"] = (adv_weights.sum(-1).square() / adv_weights.square().sum(-1).clamp(min=1e-30)
                             / adv_weights.shape[-1])
    mass = imitation.sum(-1)
    out["imitation_ess"] = mass.square() / imitation.square().sum(-1).clamp(min=1e-30) / imitation.shape[-1]
    out["actor_shared_share"] = (imitation * shared).sum(-1) / mass.clamp(min=1e-30)
    return out
