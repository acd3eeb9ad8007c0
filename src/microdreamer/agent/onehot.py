"""Linear layers on model features ``[h, z]`` whose ``z`` part is an exact one-hot sample.

The features of imagined and replayed states are ``[deter, stoch]`` with ``stoch`` the
flattened one-hot sample of 32 categoricals of 32 classes: 1024 of the 1280-1536 inputs of
every head's first layer, of which 32 are ones. ``onehot @ W`` is the sum of 32 rows of
``W``, which ``F.embedding_bag`` gathers without multiplying by the zeros. On the dev CPU
(2 threads, float32) a head's first layer on 16k imagined states took 64 ms as a GEMM and
33 ms split into a GEMM over ``deter`` and the gather; the weight gradient of the one-hot
part, an embedding bag over the transposed index, 20 ms against 42. The result is the
same function (the sums differ only in float rounding order).

Only used where it pays and is exact: float32 maths on the CPU (bf16 GEMMs run ~10x faster
there and gain nothing), at least :data:`MIN_CLASSES` classes, and one-hot parts that need
no gradient (imagination states, the replay value's detached features). The world model's
heads, whose straight-through gradient reaches the one-hot, stay dense.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .runtime import autocast_dtype

# The gather replaces a GEMM over all classes by a sum over one per latent, which pays
# once the one-hot is sparse enough: per update (dev CPU, 2 threads) 1-2% faster with 16
# classes (the tiny preset), 2-3% slower with 4 or 8 (size1m, the learning tests).
MIN_CLASSES = 16


class OneHot:
    """Where the ones of a feature tensor's one-hot tail are.

    ``feat`` (..., start + latents * classes), its last ``latents * classes`` columns
    exactly one-hot per latent. ``index`` (M, latents) holds each row's flat positions
    within the tail; the transposed map (which rows have a one in each column) is built on
    first use, by the weight gradient.
    """

    def __init__(self, index: torch.Tensor, start: int, width: int) -> None:
        self.index, self.start, self.width = index, start, width
        self._transposed: tuple[torch.Tensor, torch.Tensor] | None = None

    @classmethod
    def of(cls, feat: torch.Tensor, latents: int, classes: int) -> OneHot:
        """Read the positions of the ones from ``feat``'s tail (one pass over it)."""
        width = latents * classes
        tail = feat[..., feat.shape[-1] - width:].reshape(-1, classes)
        # each class's number summed with the one-hot weights: a matrix-vector product,
        # 4x faster than argmax here; round() absorbs straight-through rounding (1 +- ulp)
        pos = tail @ torch.arange(classes, dtype=tail.dtype, device=tail.device)
        offsets = torch.arange(latents, device=feat.device) * classes
        return cls(pos.round().long().view(-1, latents) + offsets, feat.shape[-1] - width,
                   width)

    def tail(self) -> OneHot:
        """The same map for the one-hot tail on its own (``feat[..., start:]``)."""
        return OneHot(self.index, 0, self.width)

    def rows(self, leading: tuple[int, ...], keep: slice) -> OneHot:
        """The same map for ``feat[:, keep]`` of a feature tensor with ``leading`` dims."""
        index = self.index.view(*leading, -1)[:, keep].reshape(-1, self.index.shape[-1])
        return OneHot(index, self.start, self.width)

    def transposed(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, offsets): the rows with a one in column j are
        ``rows[offsets[j]:offsets[j + 1]]``, ascending (so a bag reads memory in order)."""
        if self._transposed is None:
            flat = self.index.flatten()
            _, order = torch.sort(flat, stable=True)
            counts = torch.bincount(flat, minlength=self.width)
            rows = torch.div(order, self.index.shape[-1], rounding_mode="floor")
            self._transposed = rows, counts.cumsum(0) - counts
        return self._transposed


class _OneHotLinear(torch.autograd.Function):
    """y = dense @ w_dense.T + onehot @ w_hot.T; gradients for the weights only."""

    @staticmethod
    def forward(ctx, dense: torch.Tensor, w_dense: torch.Tensor, w_hot: torch.Tensor,
                onehot: OneHot) -> torch.Tensor:
        y = dense @ w_dense.t()
        y += F.embedding_bag(onehot.index, w_hot.t().contiguous(), mode="sum")
        ctx.save_for_backward(dense)
        ctx.onehot = onehot
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (dense,) = ctx.saved_tensors
        g = g.contiguous()
        gw_dense = g.t() @ dense if ctx.needs_input_grad[1] else None
        gw_hot = None
        if ctx.needs_input_grad[2]:
            rows, offsets = ctx.onehot.transposed()
            gw_hot = F.embedding_bag(rows, g, offsets, mode="sum").t()
        return None, gw_dense, gw_hot, None


def pays(x: torch.Tensor) -> bool:
    """Whether a linear layer on features ``x`` with a one-hot tail takes the gather path
    (see the module docstring)."""
    return (x.device.type == "cpu" and x.dtype == torch.float32
            and autocast_dtype("cpu") is None and not x.requires_grad
            and not (torch.is_grad_enabled() and torch.compiler.is_compiling()))


def onehot_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                  onehot: OneHot) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` for ``x`` (..., F) whose tail is ``onehot``, with
    gradients for ``weight`` and ``bias``; ``x`` must not need one (:func:`pays`)."""
    if x.requires_grad:
        raise ValueError("onehot_linear passes no gradient to its input; use F.linear for "
                         "features that need one")
    lead, start = x.shape[:-1], onehot.start
    dense = x[..., :start].reshape(onehot.index.shape[0], start)
    if torch.is_grad_enabled():
        y = _OneHotLinear.apply(dense, weight[:, :start], weight[:, start:], onehot)
    else:  # plain ops, which torch.compile traces (the imagination step)
        y = F.embedding_bag(onehot.index, weight[:, start:].t().contiguous(), mode="sum")
        if start:
            y = y + dense @ weight[:, :start].t()
    if bias is not None:
        y = y + bias
    return y.view(*lead, -1)
