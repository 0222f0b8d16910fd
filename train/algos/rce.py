r"""RCE, recursive classification of examples (Eysenbach, Salakhutdinov and Levine, 2021:
"Replacing Rewards with Examples: Example-Based Policy Search via Recursive Classification"),
multi-task, with row weights and the CQL(H) regulariser the UDS paper adds to its RCE baseline.

RCE learns no reward. Per task it has a set of *success examples* (states where the task is
solved) and unlabelled transitions, and it trains a classifier ``C(x, a) = sigmoid(l(x, a))``
whose odds ``w = C / (1 - C)`` estimate the discounted probability of reaching a success
example in the future (the paper's Lemma: the Bayes-optimal classifier of the objective below
satisfies ``C/(1-C) = (1-gamma) p_U(e=1|s,a) + gamma E[w(s',a')]``, a Bellman equation on
the odds). The paper's critic objective (the classifier update of its Algorithm 1, RCE), to be
maximised::

    L(theta) = (1 - gamma) E_{s* ~ examples, a* ~ pi(.|s*)} [ log C(s*, a*) ]
             + E_{(s, a, s') ~ data} [ gamma w log C(s, a) + log(1 - C(s, a)) ],
    w = Cbar(s', a') / (1 - Cbar(s', a')),   a' ~ pi(.|s'),   Cbar: target classifier, no gradient

Implemented in the equivalent weighted cross-entropy form of the paper's reference code (since
``gamma w log C + log(1 - C) = (1 + gamma w) [y log C + (1 - y) log(1 - C)]``)::

    y = gamma w / (1 + gamma w)                       label of a transition   (no gradient)
    L_C = mean_b  v_b (1 + gamma w_b) sum_k BCE(l_k(x_b, a_b), y_b)
        + (1 - gamma) sum_b m_b v_b sum_k BCE(l_k(x_b, a*_b), 1) / max(1, sum_b m_b)

with ``BCE(l, y) = -y log sigmoid(l) - (1 - y) log(1 - sigmoid(l))``, twin classifiers ``k``
(both regress onto the same label, made from the min over the target twins: min of C is the min
of the logit), ``v`` the row weight and ``m`` the example mask below. Two choices of ours:

- Terminals: ``w = (1 - d) exp(lbar(x', a'))``: after a terminal there is no future, so the row
  is a plain negative (label 0, weight 1). (The reference ignores terminals by default; its
  environments have none.) ``lbar`` is clamped at ``LOGIT_MAX`` so ``w`` stays finite.
- Success examples are the batch's *own* rows whose raw reward is 1: a row is an example when
  ``(r - reward_bias) / reward_scale >= 0.5`` (binary rewards). The reward label is used only to
  pick the example set, never as a reward: nothing else in RCE reads ``r``. On a build that
  shares as ``uds`` does (policy ``rce``) every shared row has reward 0, so the examples are
  exactly the task's own reward-1 rows. The example state ``s*`` is the row's ``s``; its action
  is ``a* ~ pi(.|s*)`` (the paper's choice), the same reparameterised sample the actor uses,
  detached. A batch holds the task's examples at their frequency in its data, so the examples
  term is a mean over the examples the batch happens to contain (zero when it has none).

CQL(H) regulariser on the classifier's logits, exactly :func:`train.algos.cql.cql_penalty` with
``Q = l`` (``cql_alpha``, ``cql_temperature``, ``n_sampled_actions``, optional Lagrange), over
the transitions with their row weights; ``L_cql`` as in :mod:`train.algos.cql`. ``cql_alpha: 0`` drops
the term and its sampled actions: RCE as its paper states it. The term acts on logits, which
the classifier loss does not hold in place (its gradient vanishes as a logit falls below its
label's), so at a fixed weight it can pull every logit down without bound.

Actor, maximising the classifier (the reference's actor loss) with the SAC entropy term and
CQL's automatic temperature (``auto_entropy``, ``init_alpha``, ``target_entropy``)::

    L_pi = mean_b  v_b (alpha log pi(a~|x) - min_k C_k(x, a~))          (classifier detached)

The exported critic (``Agent.q``) is ``min_k l_k``, the classifier's logit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import torch
import torch.nn.functional as F
from pydantic import model_validator
from torch import Tensor

from train.algos import cql
from train.algos.base import Algorithm
from train.algos.cql import LOG_STD_MAX, LOG_STD_MIN, noise
from train.losses import Batch

if TYPE_CHECKING:
    from train.agent import Agent

LOGIT_MAX = 30.0  # w = exp(logit) <= e^30: finite in fp32, far beyond any odds the data supports

__all__ = ["ALGORITHM", "LOG_STD_MAX", "LOG_STD_MIN", "RCEConfig", "classifier_loss", "example_mask", "labels",
           "losses", "noise"]


class RCEConfig(cql.CQLConfig):
    """RCE's section: CQL's fields (penalty on the logits, entropy, sampled actions)."""

    @model_validator(mode="after")
    def _rce_examples(self) -> RCEConfig:
        if self.algorithm == "rce" and self.reward_scale == 0:
            raise ValueError("rce picks its success examples by the raw reward, so reward_scale must not be 0")
        return self


def example_mask(rewards: Tensor, reward_scale: float, reward_bias: float) -> Tensor:
    """Success examples among the rows, (R, B) float in {0, 1}: raw reward ``>= 0.5``."""
    raw = (rewards - reward_bias) / reward_scale
    return (raw >= 0.5).float()


def labels(next_logits: Tensor, terminals: Tensor, discount: float) -> tuple[Tensor, Tensor]:
    """Transition labels ``y = gamma w / (1 + gamma w)`` and weights ``1 + gamma w``, (R, B) each.

    ``w = (1 - d) exp(lbar')`` from the target classifier's logits at ``(x', a')`` (R, B).
    """
    gamma_w = discount * (1.0 - terminals) * next_logits.clamp(max=LOGIT_MAX).exp()
    return gamma_w / (1.0 + gamma_w), 1.0 + gamma_w


def classifier_loss(
    logits: Tensor,  # (R, 2, B) twin logits at the data (x, a)
    example_logits: Tensor,  # (R, 2, B) twin logits at (x, a*), a* ~ pi(.|x)
    targets: Tensor,  # (R, B) labels y (no gradient)
    label_weights: Tensor,  # (R, B) 1 + gamma w (no gradient)
    examples: Tensor,  # (R, B) example mask m
    weights: Tensor,  # (R, B) row weights v
    discount: float,
) -> Tensor:
    """The RCE classifier loss ``L_C`` of the module docstring, (R,)."""
    bce = F.binary_cross_entropy_with_logits(logits, targets[:, None].expand_as(logits), reduction="none")
    transitions = (weights * label_weights * bce.sum(1)).mean(-1)
    positive = F.binary_cross_entropy_with_logits(
        example_logits, torch.ones_like(example_logits), reduction="none"
    ).sum(1)
    counts = examples.sum(-1).clamp(min=1.0)
    return transitions + (1.0 - discount) * (examples * weights * positive).sum(-1) / counts


def losses(agent: Agent, batch: Batch, draws: tuple[Tensor, ...]) -> tuple[Tensor, dict[str, Tensor]]:
    """Summed RCE (+ CQL) loss of every run (scalar, for backward) and per-run metrics (R,)."""
    cfg = cast(RCEConfig, agent.cfg)
    step = cql.actor_step(agent, batch, draws[0])
    with torch.no_grad():
        targets, label_weights = labels(step.next_value, batch.terminal, cfg.discount)
        examples = example_mask(batch.reward, cfg.reward_scale, cfg.reward_bias)
    actions = [batch.action.unsqueeze(2), step.a_pi.detach().unsqueeze(2)]
    conservative = cfg.cql_alpha > 0
    if conservative:
        proposed, log_dens = cql.proposals(agent, step, draws)
        actions.append(proposed)
    l_all = agent.critic_q(step.x, torch.cat(actions, dim=2))  # (R, 2, B, 2 [+ 3n])
    loss_c = classifier_loss(l_all[..., 0], l_all[..., 1], targets, label_weights, examples, batch.weight,
                             cfg.discount)  # fmt: skip
    total, metrics = loss_c, {"q_loss": loss_c}
    if conservative:
        loss_cql, cql_metrics = cql.conservative_term(agent, l_all[..., 2:], log_dens, l_all[..., 0], batch.weight)
        total, metrics = total + loss_cql, {**metrics, **cql_metrics}
    loss_actor, actor_metrics, c_pi = cql.actor_losses(agent, step, batch.weight, torch.sigmoid)
    metrics = {**metrics, **actor_metrics, "q_mean": l_all[..., 0].mean((1, 2)), "c_mean": c_pi.mean(-1),
               "label_mean": targets.mean(-1), "examples": examples.mean(-1)}  # fmt: skip
    return (total + loss_actor).sum(), {k: v.detach() for k, v in metrics.items()}


ALGORITHM = Algorithm(
    name="rce",
    summary="RCE: a classifier of the task's reward-1 rows as success examples, with the CQL penalty",
    settings=RCEConfig,
    losses=losses,
    noise=noise,
    sample=cql.sample,
    log_std_range=(LOG_STD_MIN, LOG_STD_MAX),
    sampled_actions=lambda cfg: 3 * cfg.n_sampled_actions,
    scalars=cql.SCALARS,
)
