"""Weight gradients of an unrolled recurrent loop, computed once instead of once per step.

Filtering a (16, 64) replay batch runs the RSSM's layers 64 times on 16 rows each. Autograd
then computes and sums 64 full-size weight gradients per layer: at sheeprl's S dimensions
(2.5M recurrent weights, bf16) the loop's backward took 0.20 s against 0.10 s forward.
Within :func:`deferred_weight_grads` a layer instead keeps each step's input and output
gradient and computes its weight gradient in one matrix product over all steps when the
backward pass has finished the loop (the same sum, accumulated in float32 inside the
product rather than step by step in the weight's dtype); the backward then takes 0.14 s.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator

import torch
from torch import nn

from .nets import block_matmul
from .runtime import autocast_dtype


class _Deferred:
    """One layer during one loop: its compute-dtype weights and the steps' (input, grad)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None,
                 groups: int | None) -> None:
        self.dtype = autocast_dtype(weight.device.type) or weight.dtype
        self.weight, self.bias, self.groups = weight, bias, groups
        self.w = weight.detach().to(self.dtype)
        # float32 16-row products with the (out, in) weight transposed ran 2-3x slower
        # than with an (in, out) copy (MKL, dev CPU); bf16 ones do not gain from the copy
        self.wt = None
        if groups is None:
            self.wt = self.w.t().contiguous() if self.dtype == torch.float32 else self.w.t()
        # as in eager: autocast's linear adds the bias in its dtype, BlockLinear's float32
        # bias promotes the output (the block GRU's gates and state stay float32)
        self.b = None if bias is None else bias.detach().to(
            self.dtype if groups is None else bias.dtype)
        self.inputs: list[torch.Tensor] = []
        self.grads: list[torch.Tensor] = []
        # every step takes this token as an input, so autograd runs _Collect.backward
        # only once all steps' backward calls have delivered their pairs
        self.token = _Collect.apply(weight, bias, self)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return _Step.apply(x, self.token, self)

    def product(self, x: torch.Tensor) -> torch.Tensor:
        """The layer's map without bias, block-diagonal when grouped."""
        if self.groups is None:
            return x @ self.wt
        return block_matmul(x, self.w)

    def input_grad(self, g: torch.Tensor) -> torch.Tensor:
        """Gradient of :meth:`product` with respect to its input."""
        if self.groups is None:
            return g @ self.w
        return block_matmul(g, self.w.transpose(1, 2))


class _Collect(torch.autograd.Function):
    """weight, bias -> token; backward: the weight and bias gradients of all steps."""

    @staticmethod
    def forward(ctx, weight: torch.Tensor, bias: torch.Tensor | None, state: _Deferred
                ) -> torch.Tensor:
        ctx.state = state
        return weight.new_zeros(())

    @staticmethod
    def backward(ctx, _: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        st: _Deferred = ctx.state
        if not st.inputs:
            return None, None, None
        x, g = torch.cat(st.inputs), torch.cat(st.grads)
        st.inputs, st.grads = [], []
        if st.groups is None:
            gw = g.t() @ x
        else:
            n = x.shape[0]
            xb = x.view(n, st.groups, -1).transpose(0, 1)
            gb = g.view(n, st.groups, -1).transpose(0, 1)
            gw = torch.bmm(xb.transpose(1, 2), gb)
        gbias = None if st.bias is None else g.sum(0).to(st.bias.dtype)
        return gw.to(st.weight.dtype), gbias, None


class _Step(torch.autograd.Function):
    """One step's layer output; backward returns only the input gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, token: torch.Tensor, state: _Deferred) -> torch.Tensor:
        xl = x.to(state.dtype)
        y = state.product(xl)
        if state.b is not None:
            y = y + state.b
        ctx.save_for_backward(xl)
        ctx.state, ctx.in_dtype = state, x.dtype
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        (xl,) = ctx.saved_tensors
        st: _Deferred = ctx.state
        g = g.to(st.dtype)
        st.inputs.append(xl)
        st.grads.append(g)
        gx = st.input_grad(g).to(ctx.in_dtype)
        return gx, g.new_zeros(()), None


@contextlib.contextmanager
def deferred_weight_grads(layers: Iterable[nn.Module]) -> Iterator[None]:
    """Within the block, ``layers`` (:class:`~.nets.Linear`, :class:`~.nets.BlockLinear`)
    defer their weight gradients to one product over all their calls.

    A no-op without gradients (no_grad, frozen weights) and inside ``torch.compile``.
    """
    active = torch.is_grad_enabled() and not torch.compiler.is_compiling()
    layers = [m for m in layers if active and m.weight.requires_grad]
    for m in layers:
        m.deferred = _Deferred(m.weight, m.bias, getattr(m, "groups", None))
    try:
        yield
    finally:
        for m in layers:
            m.deferred = None
