"""Stacked MLPs and the kernels that run them: R runs x K members in one set of tensors.

A linear layer holds weights shaped ``(R, K, in, out)`` (R runs, K members: 1 for an actor, 2
for twin critics). Two ways to apply a stack, the same numbers:

- one ``bmm`` per layer over all R * K members (GPUs, and small layers on CPU, where per-call
  overhead dominates), the critic's first layer split into a state part computed once per row
  and an action part per sampled action; on CPU the layers after it are one
  :func:`stacked_mlp` with the same native backward kernels;
- per member, one :func:`mlp` (large activations on CPU): a oneDNN matmul per layer with the
  bias and ReLU fused into it where oneDNN is available, and a backward pass whose
  elementwise work runs as native kernels (:mod:`train.kernels`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from train import kernels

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


def _affine(x: Tensor, w_t: Tensor, b: Tensor, relu: bool) -> Tensor:
    """``act(x @ w + b)`` from ``w_t = w.T`` (out, in): one oneDNN matmul with the bias and ReLU
    inside it where available."""
    if x.device.type == "cpu" and fused_linear_available():
        return torch.ops.mkldnn._linear_pointwise(x, w_t, b, "relu" if relu else "none", [], "")
    y = torch.addmm(b, x, w_t.t())
    return F.relu_(y) if relu else y


class _MemberMLP(torch.autograd.Function):
    """One member's ReLU MLP with its forward and backward passes written out.

    Forward: one fused matmul + bias + ReLU per layer (:func:`_affine`), so each (N, out)
    activation is written once. Backward, from the last layer down: the weight gradient
    ``h.T @ g`` and the input gradient ``g @ w.T`` are matmuls; the ReLU mask and the next
    layer's bias gradient are one pass of a native kernel (:mod:`train.kernels`) over that
    input gradient, in place; a one-output layer (the critic's) needs no matmul at all: its
    outer product, mask, bias sum and weight gradient are one kernel pass; and when nobody needs
    the input's gradient, a narrow first layer's gradients come out of the second layer's mask
    pass. Without the kernels, the same steps run as torch ops.
    Inputs: ``x, w_0, b_0, w_1, b_1, ...`` (x (N, in), w_i (in_i, out_i), b_i (out_i,)).
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, *params: Tensor) -> Tensor:  # noqa: D102
        n = len(params) // 2
        transposed = [w.t() for w in params[0::2]]  # (out, in) views, as oneDNN's linear takes them
        hidden = [x]
        for i in range(n):
            hidden.append(_affine(hidden[-1], transposed[i], params[2 * i + 1], relu=i < n - 1))
        ctx.save_for_backward(*hidden[:-1], *transposed)
        return hidden[-1]

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # noqa: D102
        saved = ctx.saved_tensors
        n = len(saved) // 2
        inputs, transposed, need = saved[:n], saved[n:], ctx.needs_input_grad
        grads: list[Tensor | None] = [None] * (1 + 2 * n)  # x, w_0, b_0, w_1, ...
        dtype = transposed[0].dtype
        g = grad.contiguous()  # dL/d(pre-activation) of layer i
        bias_grad: Tensor | None = None  # its column sums, when a kernel made them
        for i in reversed(range(n)):
            h, w_t = inputs[i], transposed[i]  # layer i's input, and its weight transposed
            if need[2 + 2 * i]:
                grads[2 + 2 * i] = (g.sum(0) if bias_grad is None else bias_grad).to(dtype)
            if i == 0:
                if need[1]:
                    grads[1] = h.t().mm(g)
                if need[0]:
                    grads[0] = g.mm(w_t)
                break
            # h is layer i - 1's ReLU output: find g and bias_grad for layer i - 1
            if g.shape[1] == 1 and kernels.supports(g, w_t, h):
                g, bias_grad, weight_grad = kernels.outer_relu_backward(g.view(-1), w_t.view(-1), h)
                if need[1 + 2 * i]:
                    grads[1 + 2 * i] = weight_grad.to(dtype).view(-1, 1)
                continue
            if need[1 + 2 * i]:
                grads[1 + 2 * i] = h.t().mm(g)
            upstream = g.mm(w_t)
            if i == 1 and not need[0] and _small_input(inputs[0], h):
                # layer 0's gradients in the same pass as its mask; its own g is never stored
                bias_0, weight_0 = kernels.relu_backward_xtg(upstream, h, inputs[0])
                grads[1] = weight_0.to(dtype) if need[1] else None
                grads[2] = bias_0.to(dtype) if need[2] else None
                break
            g, bias_grad = _through_relu(upstream, h)
        return tuple(grads)


def _through_relu(upstream: Tensor, h: Tensor) -> tuple[Tensor, Tensor | None]:
    """``upstream`` masked by ``h > 0`` (h: a ReLU's output, (rows, width) or (G, rows, width)) and
    its sums over rows (float32): one native kernel pass, in place. Without the kernels, torch's
    ``threshold_backward`` and None for the sums (the caller sums if it needs them)."""
    if kernels.supports(upstream, h):
        return kernels.relu_backward_colsum(upstream, h, out=upstream)
    return torch.ops.aten.threshold_backward(upstream, h, 0), None


def _small_input(x: Tensor, h: Tensor) -> bool:
    """Whether layer 0's weight gradient goes to :func:`kernels.relu_backward_xtg`."""
    return x.shape[1] <= kernels.XTG_MAX_INPUTS and kernels.supports(x, h)


def mlp(x: Tensor, layers: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
    """One member's MLP, ReLU between layers: x (N, in), layers of w (in, out) and b (out,).

    Runs in the weights' dtype (x and the biases are cast to it) as :class:`_MemberMLP`.
    """
    dtype = layers[0][0].dtype
    params = [t for w, b in layers for t in (w, b.to(dtype))]
    return _MemberMLP.apply(x.to(dtype).contiguous(), *params)


class _StackedLayers(torch.autograd.Function):
    """M stacked ReLU MLPs, one ``bmm`` per layer over all of them, backward written out (CPU).

    The bmm counterpart of :class:`_MemberMLP`: the ReLU masks, bias sums and one-output layers
    of the backward pass go through the native kernels with one row group per network.
    ``relu_input``: the input is a pre-activation and a ReLU comes first (the critic's first
    layer is computed outside, split into an action part, the input, and a state part,
    ``row_bias`` (M, B, in), shared by each of B groups of N / B consecutive rows and added
    before that ReLU).
    Inputs: ``x (M, N, in), row_bias or None, relu_input, w_0 (M, in, out), b_0 (M, out), w_1, ...``.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, row_bias: Tensor | None, relu_input: bool, *params: Tensor) -> Tensor:  # noqa: D102
        n = len(params) // 2
        h = x
        if row_bias is not None:
            m, groups, width = row_bias.shape
            h = torch.add(x.view(m, groups, -1, width), row_bias.unsqueeze(2)).view(x.shape)
        if relu_input:
            h = F.relu_(h) if h is not x else torch.relu(h)
        hidden = [h]
        for i in range(n):
            z = torch.baddbmm(params[2 * i + 1].unsqueeze(1), hidden[-1], params[2 * i])
            hidden.append(F.relu_(z) if i < n - 1 else z)
        ctx.relu_input, ctx.groups = relu_input, None if row_bias is None else row_bias.shape[1]
        ctx.save_for_backward(*hidden[:-1], *params[0::2])
        return hidden[-1]

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # noqa: D102
        saved = ctx.saved_tensors
        n = len(saved) // 2
        inputs, weights, need = saved[:n], saved[n:], ctx.needs_input_grad
        grads: list[Tensor | None] = [None] * (3 + 2 * n)  # x, row_bias, relu_input, w_0, b_0, w_1, ...
        dtype = weights[0].dtype
        g = grad.contiguous()  # dL/d(pre-activation) of layer i, (M, N, out_i)
        bias_grad: Tensor | None = None  # its sums over rows (M, out_i), when a kernel made them
        for i in reversed(range(n)):
            h, w = inputs[i], weights[i]  # layer i's input (M, N, in_i), weights (M, in_i, out_i)
            if need[4 + 2 * i]:
                grads[4 + 2 * i] = (g.sum(1) if bias_grad is None else bias_grad).to(dtype)
            if i == 0 and not (ctx.relu_input and (need[0] or need[1])):
                if need[3]:
                    grads[3] = torch.bmm(h.transpose(1, 2), g)
                if need[0]:
                    grads[0] = torch.bmm(g, w.transpose(1, 2))
                break
            # h is a ReLU output: find g (and bias_grad) at its pre-activation
            if i > 0 and g.shape[-1] == 1 and kernels.supports(g, w, h):
                g, bias_grad, weight_grad = kernels.outer_relu_backward(g[..., 0], w[..., 0], h)
                if need[3 + 2 * i]:
                    grads[3 + 2 * i] = weight_grad.to(dtype).unsqueeze(-1)
                continue
            if need[3 + 2 * i]:
                grads[3 + 2 * i] = torch.bmm(h.transpose(1, 2), g)
            upstream = torch.bmm(g, w.transpose(1, 2))
            if i > 0:
                g, bias_grad = _through_relu(upstream, h)
                continue
            # the input's pre-activation; with a row bias, its gradient is the sum over each row group
            m, rows, width = h.shape
            groups = ctx.groups or 1
            shape = (m * groups, rows // groups, width)
            g, sums = _through_relu(upstream.view(shape), h.view(shape))
            if sums is None:
                sums = g.sum(1)
            grads[0] = g.view(h.shape) if need[0] else None
            grads[1] = sums.view(m, groups, width).to(dtype) if need[1] else None
        return tuple(grads)


def _written_out(t: Tensor) -> bool:
    """Whether the bmm path runs as :func:`stacked_mlp` (CPU) or as plain autograd ops (CUDA)."""
    return t.device.type == "cpu"


def stacked_mlp(
    h: Tensor,
    layers: Sequence[tuple[Tensor, Tensor]],
    relu_input: bool = False,
    row_bias: Tensor | None = None,
) -> Tensor:
    """Stacked layers (w (R, K, in, out), b (R, K, out)) on h (R*K, N, in) as :class:`_StackedLayers`,
    in the weights' dtype; ReLU between layers (and first, with ``relu_input``, after adding
    ``row_bias`` (R*K, B, in) to each of B groups of rows), none at the end."""
    dtype = layers[0][0].dtype
    params = []
    for w, b in layers:
        m = w.shape[0] * w.shape[1]
        params += [w.reshape(m, *w.shape[2:]), b.reshape(m, -1).to(dtype)]
    bias = None if row_bias is None else row_bias.to(dtype).contiguous()
    return _StackedLayers.apply(h.to(dtype).contiguous(), bias, relu_input, *params)


def run_layers(
    h: Tensor, layers: Sequence[tuple[Tensor, Tensor]], per_member: bool | None = None
) -> Tensor:
    """Apply stacked layers to h (M, N, in), M = R*K; ReLU between layers, none at the end.

    ``per_member``: each member runs as its own :func:`mlp` (faster on CPU for large
    activations); otherwise one ``bmm`` per layer covers all members (GPUs, and small layers on
    CPU, where per-call overhead dominates). None: per member on CPU.
    """
    if per_member is None:
        per_member = h.device.type == "cpu"
    if per_member:
        flat = [(w.reshape(-1, *w.shape[2:]), b.reshape(-1, b.shape[-1])) for w, b in layers]
        return torch.stack([mlp(x, [(w[j], b[j]) for w, b in flat]) for j, x in enumerate(h.unbind(0))])
    if _written_out(h):
        return stacked_mlp(h, layers)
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
    if _written_out(x) and len(layers) > 1:
        out = stacked_mlp(action_part, layers[1:], relu_input=True, row_bias=state_part)
        return out.view(runs, k, rows, per_row)
    hidden = action_part.view(m, rows, per_row, -1) + state_part.unsqueeze(2)  # (R*K, B, S, H)
    if len(layers) == 1:
        return hidden.view(runs, k, rows, per_row)
    hidden = F.relu(hidden, inplace=True).view(m, rows * per_row, -1)
    out = run_layers(hidden, layers[1:], per_member=False)
    return out.view(runs, k, rows, per_row)


def _critic_values_per_member(
    layers: Sequence[tuple[Tensor, Tensor]], x: Tensor, actions: Tensor
) -> Tensor:
    """:func:`critic_values` with one :func:`mlp` per member (faster on CPU).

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
            outs.append(mlp(inputs, [(w[r, j], b[r, j]) for w, b in layers]))
    return torch.stack(outs).view(runs, -1, rows, per_row)


def cast_layers(
    layers: Sequence[tuple[Tensor, Tensor]], dtype: torch.dtype | None
) -> list[tuple[Tensor, Tensor]]:
    """Layers cast to ``dtype`` once (differentiable), so matmuls do not cast them per call."""
    if dtype is None:
        return list(layers)
    return [(w.to(dtype), b.to(dtype)) for w, b in layers]
