"""Stacked MLPs and the kernels that run them: R runs x K members in one set of tensors.

A linear layer holds weights shaped ``(R, K, in, out)`` (R runs, K members: 1 for an actor, 2
for twin critics). Two ways to apply a stack, the same numbers:

- one ``bmm`` per layer over all R * K members (GPUs, and small layers on CPU, where per-call
  overhead dominates), the critic's first layer split into a state part computed once per row
  and an action part per sampled action;
- per member, a chain of :func:`linear` calls (large activations on CPU), each one oneDNN
  matmul with the bias and ReLU fused into it where oneDNN is available.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ALL = slice(None)
# Activation elements per member (rows x actions per row x width) above which, on CPU, a chain of
# per-member matmuls beats one bmm over all runs (measured by benchmarks/bench_grid.py --shape)
PER_MEMBER_MIN_ELEMENTS = 1 << 20




class StackedMLP(nn.Module):
    """R x K independent ReLU MLPs; layer i has weight (R, K, in, out) and bias (R, K, out)."""

    def __init__(self, n_runs: int, n_members: int, sizes: Sequence[int]) -> None:
        super().__init__()
        self.n_runs, self.n_members = n_runs, n_members
        pairs = list(zip(sizes[:-1], sizes[1:], strict=True))
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(n_runs, n_members, i, o)) for i, o in pairs]
        )
        self.biases = nn.ParameterList([nn.Parameter(torch.empty(n_runs, n_members, o)) for _, o in pairs])

    @torch.no_grad()
    def reset_run(self, run: int, generator: torch.Generator) -> None:
        """Initialise one run like ``nn.Linear`` (uniform +-1/sqrt(fan_in)) from ``generator``."""
        for w, b in zip(self.weights, self.biases, strict=True):
            bound = 1.0 / math.sqrt(w.shape[2])
            for k in range(self.n_members):
                for p in (w[run, k], b[run, k]):
                    p.copy_(torch.rand(p.shape, generator=generator) * 2 * bound - bound)

    def layers(self, detach: bool = False, runs: slice = ALL) -> list[tuple[Tensor, Tensor]]:
        """(weight, bias) per layer of some runs, optionally detached (gradients to inputs only)."""
        pairs = [(w[runs], b[runs]) for w, b in zip(self.weights, self.biases, strict=True)]
        return [(w.detach(), b.detach()) for w, b in pairs] if detach else pairs

    def forward(self, x: Tensor, detach: bool = False, runs: slice = ALL) -> Tensor:
        """x (R*K, N, in) -> (R*K, N, out), R the number of runs selected by ``runs``."""
        return run_layers(x, self.layers(detach, runs))


@functools.cache
def fused_linear_available() -> bool:
    """Whether oneDNN's fused matmul + bias + ReLU (``torch.ops.mkldnn._linear_pointwise``) runs here."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        torch.ops.mkldnn._linear_pointwise(torch.ones(2, 3), torch.ones(4, 3), torch.zeros(4), "relu", [], "")
    except (RuntimeError, AttributeError, NotImplementedError):
        return False
    return True


class _FusedLinear(torch.autograd.Function):
    """``y = act(x @ w + b)`` on CPU as one oneDNN matmul with the bias and ReLU applied inside it.

    The forward pass writes the (N, out) activations once instead of three times (matmul, bias,
    ReLU), which is most of the cost of these memory-bound layers. The backward pass is the
    usual one: the ReLU mask from the saved output, then two matmuls and the bias sum.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, w: Tensor, b: Tensor, relu: bool) -> Tensor:  # noqa: D102
        y = torch.ops.mkldnn._linear_pointwise(x, w.t(), b, "relu" if relu else "none", [], "")
        ctx.relu = relu
        ctx.save_for_backward(x, w, y if relu else None)
        return y

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # noqa: D102
        x, w, y = ctx.saved_tensors
        if ctx.relu:
            grad = torch.ops.aten.threshold_backward(grad, y, 0)
        grad_x = grad.mm(w.t()) if ctx.needs_input_grad[0] else None
        grad_w = x.t().mm(grad) if ctx.needs_input_grad[1] else None
        grad_b = grad.sum(0) if ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b, None


def linear(x: Tensor, w: Tensor, b: Tensor, relu: bool) -> Tensor:
    """``act(x @ w + b)`` for x (N, in), w (in, out), b (out,), in w's dtype.

    On CPU with oneDNN this is :class:`_FusedLinear`; elsewhere a matmul, then in-place bias and
    ReLU (safe for autograd: the matmul's backward needs only its inputs).
    """
    x = x.to(w.dtype)
    if x.device.type == "cpu" and fused_linear_available():
        return _FusedLinear.apply(x, w, b.to(w.dtype), relu)
    y = torch.mm(x, w).add_(b.to(w.dtype))
    return F.relu_(y) if relu else y


def run_layers(
    h: Tensor, layers: Sequence[tuple[Tensor, Tensor]], per_member: bool | None = None
) -> Tensor:
    """Apply stacked layers to h (M, N, in), M = R*K; ReLU between layers, none at the end.

    ``per_member``: each member runs its own chain of :func:`linear` (faster on CPU for large
    activations); otherwise one ``bmm`` per layer covers all members (GPUs, and small layers on
    CPU, where per-call overhead dominates). None: per member on CPU.
    """
    if per_member is None:
        per_member = h.device.type == "cpu"
    if per_member:
        members = list(h.unbind(0))
        for i, (w, b) in enumerate(layers):
            ws, bs = w.reshape(-1, *w.shape[2:]), b.reshape(-1, b.shape[-1])
            relu = i < len(layers) - 1
            members = [linear(x, ws[j], bs[j], relu) for j, x in enumerate(members)]
        return torch.stack(members)
    for i, (w, b) in enumerate(layers):
        m = w.shape[0] * w.shape[1]
        h = torch.bmm(h, w.reshape(m, *w.shape[2:]))
        h = h.add_(b.reshape(m, 1, -1).to(h.dtype))
        if i < len(layers) - 1:
            h = F.relu_(h)
    return h


def critic_values(
    layers: Sequence[tuple[Tensor, Tensor]], x: Tensor, actions: Tensor, per_member: bool | None = None
) -> Tensor:
    """Twin Q-values of S actions per row: x (R, B, dx), actions (R, B, S, da) -> (R, K, B, S).

    ``per_member`` as in :func:`run_layers`.
    """
    if per_member is None:
        per_member = x.device.type == "cpu"
    if per_member:
        return _critic_values_per_member(layers, x, actions)
    runs, rows, per_row, _ = actions.shape
    w1, b1 = layers[0]
    k, dx = w1.shape[1], x.shape[-1]
    m = runs * k
    xs = x.unsqueeze(1).expand(runs, k, rows, dx).reshape(m, rows, dx)
    state_part = torch.baddbmm(b1.reshape(m, 1, -1), xs, w1[:, :, :dx].reshape(m, dx, -1))
    flat = actions.reshape(runs, 1, rows * per_row, -1).expand(runs, k, -1, -1)
    w1a = w1[:, :, dx:].reshape(m, -1, w1.shape[-1])
    action_part = torch.bmm(flat.reshape(m, rows * per_row, -1), w1a)
    hidden = action_part.view(m, rows, per_row, -1) + state_part.unsqueeze(2)  # (R*K, B, S, H)
    if len(layers) == 1:
        return hidden.view(runs, k, rows, per_row)
    hidden = F.relu(hidden, inplace=True).view(m, rows * per_row, -1)
    out = run_layers(hidden, layers[1:], per_member=False)
    return out.view(runs, k, rows, per_row)


def _critic_values_per_member(
    layers: Sequence[tuple[Tensor, Tensor]], x: Tensor, actions: Tensor
) -> Tensor:
    """:func:`critic_values` with one chain of :func:`linear` per member (faster on CPU).

    The first layer sees ``[s, onehot, a_j]`` for every sampled action (the state repeated S
    times: a narrow input, cheap next to the (B * S, H) activations), so every layer is one
    fused matmul. Each member's activations stay separate tensors, so neither the forward nor
    the backward pass stacks or splits the large activations.
    """
    runs, rows, per_row, da = actions.shape
    dtype = layers[0][0].dtype
    outs = []
    for r in range(runs):
        states = x[r].to(dtype).unsqueeze(1).expand(rows, per_row, x.shape[-1])
        inputs = torch.cat([states, actions[r].to(dtype)], dim=-1).view(rows * per_row, -1)
        for j in range(layers[0][0].shape[1]):
            h = inputs
            for i, (w, b) in enumerate(layers):
                h = linear(h, w[r, j], b[r, j], relu=i < len(layers) - 1)
            outs.append(h)
    return torch.stack(outs).view(runs, -1, rows, per_row)


def cast_layers(
    layers: Sequence[tuple[Tensor, Tensor]], dtype: torch.dtype | None
) -> list[tuple[Tensor, Tensor]]:
    """Layers cast to ``dtype`` once (differentiable), so matmuls do not cast them per call."""
    if dtype is None:
        return list(layers)
    return [(w.to(dtype), b.to(dtype)) for w, b in layers]
