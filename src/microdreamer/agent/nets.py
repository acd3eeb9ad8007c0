"""Building blocks: symlog transforms, two-hot bins, unimix categoricals, norms, MLP, CNN.

Everything here is shape-generic over leading dimensions and free of Python loops over
samples, so the hot path stays a handful of large tensor ops.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .convs import StridedConv2d, StridedConvTranspose2d
from .kernels import StaticCompiled, rms_norm_silu
from .onehot import OneHot, onehot_linear
from .runtime import autocast_dtype


# --------------------------------------------------------------------------- transforms
def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * log(1 + |x|)."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`symlog`: sign(x) * (exp(|x|) - 1)."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def twohot_bins(num: int = 255, low: float = -20.0, high: float = 20.0) -> torch.Tensor:
    """Equally spaced bins in symlog space (symmetric, so the centre bin is exactly 0)."""
    if num % 2 == 1 and low == -high:
        half = torch.linspace(low, 0.0, (num + 1) // 2)
        return torch.cat([half, -half[:-1].flip(0)])
    return torch.linspace(low, high, num)


def twohot_encode(y: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Two-hot encoding of ``y`` (already in bin space) over sorted ``bins``: (..., K).

    Weights go to the two neighbouring bins in proportion to closeness; values outside the
    range put all weight on the edge bin.
    """
    k = bins.numel()
    y = y.clamp(bins[0], bins[-1])
    above = torch.bucketize(y, bins, right=False).clamp(1, k - 1)  # first bin >= y
    below = above - 1
    lo, hi = bins[below], bins[above]
    w_hi = ((y - lo) / (hi - lo)).clamp(0.0, 1.0)
    out = torch.zeros(*y.shape, k, device=y.device, dtype=y.dtype)
    out.scatter_(-1, below.unsqueeze(-1), (1.0 - w_hi).unsqueeze(-1))
    out.scatter_add_(-1, above.unsqueeze(-1), w_hi.unsqueeze(-1))
    return out


def twohot_mean(logits: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Expected value of a symexp two-hot head: symexp(sum softmax(logits) * bins)."""
    return symexp(torch.softmax(logits.float(), -1) @ bins)


def twohot_loss(logits: torch.Tensor, target: torch.Tensor, bins: torch.Tensor,
                reg_target: torch.Tensor | None = None, reg_scale: float = 0.0
                ) -> torch.Tensor:
    """Cross-entropy of a two-hot head against raw (un-squashed) ``target``: shape (...).

    With ``reg_target``, plus ``reg_scale`` times the cross-entropy against it (the
    critic's slow-critic regulariser), from the same log-softmax.
    """
    enc = twohot_encode(symlog(target.float()), bins)
    if reg_target is not None:
        enc = enc + reg_scale * twohot_encode(symlog(reg_target.float()), bins)
    return twohot_cross_entropy(logits, enc)


def twohot_cross_entropy(logits: torch.Tensor, encoded: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of logits (..., K) against two-hot targets (..., K): shape (...)."""
    return -(encoded * torch.log_softmax(logits.float(), -1)).sum(-1)


# --------------------------------------------------------------------------- categoricals
def unimix_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """(1 - unimix) * softmax(logits) + unimix * uniform."""
    probs = torch.softmax(logits, -1)
    if unimix <= 0.0:
        return probs
    return (1.0 - unimix) * probs + unimix / logits.shape[-1]


def unimix_logits(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """Log-probabilities of (1 - unimix) * softmax(logits) + unimix * uniform."""
    if unimix <= 0.0:
        return torch.log_softmax(logits, -1)
    return torch.log(unimix_probs(logits, unimix))


def sample_onehot(probs: torch.Tensor, straight_through: bool = True) -> torch.Tensor:
    """Sample a one-hot from probabilities over the last axis, with straight-through
    gradients.

    Inverse-CDF sampling: one uniform per categorical (Gumbel-max needs one per class, and
    on a (1024, 32, 32) imagination step it cost 4x as much). The straight-through term is
    only built when a gradient can flow. Taking probabilities, not log-probabilities,
    spares the imagination's prior a log and an exp per class.
    """
    cdf = probs.cumsum(-1)
    u = torch.rand_like(cdf[..., :1]) * cdf[..., -1:]  # < cdf[..., -1], so one bin is hit
    reached = cdf >= u
    onehot = (reached & ~F.pad(reached[..., :-1], (1, 0))).to(probs.dtype)  # the first one
    if straight_through and torch.is_grad_enabled() and probs.requires_grad:
        onehot = onehot + probs - probs.detach()
    return onehot


def categorical_kl(logp: torch.Tensor, logq: torch.Tensor) -> torch.Tensor:
    """KL(p || q) for log-probs over the last axis, summed over the latent axis (-2)."""
    return (logp.exp() * (logp - logq)).sum((-1, -2))


def free_bits(kl: torch.Tensor, free: float) -> torch.Tensor:
    """Clip a KL below ``free`` nats (no gradient there): max(kl, free)."""
    return torch.clamp(kl, min=free) if free > 0 else kl


# --------------------------------------------------------------------------- layers
def init_linear_(weight: torch.Tensor, scale: float = 1.0) -> None:
    """Variance-scaling (fan-average) truncated-normal init, as in the reference code."""
    if scale == 0.0:
        nn.init.zeros_(weight)
        return
    if weight.dim() == 2:
        fan_out, fan_in = weight.shape
    elif weight.dim() == 3:  # block weights (g, in, out)
        fan_in, fan_out = weight.shape[1], weight.shape[2]
    else:  # conv (out, in, kh, kw) or transposed conv (in, out, kh, kw)
        rf = weight[0, 0].numel()
        fan_out, fan_in = weight.shape[0] * rf, weight.shape[1] * rf
    std = math.sqrt(scale / ((fan_in + fan_out) / 2)) / 0.87962566103423978
    nn.init.trunc_normal_(weight, 0.0, std, -2 * std, 2 * std)


class Norm(nn.Module):
    """RMSNorm or LayerNorm over the last axis (the current code uses RMS with a scale)."""

    def __init__(self, dim: int, kind: str = "rms", eps: float = 1e-4) -> None:
        super().__init__()
        self.kind, self.eps, self.dim = kind, eps, dim
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim)) if kind == "layer" else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # weights in the input's dtype keep the fused kernels under bf16 autocast
        w = self.weight.to(x.dtype)
        if self.kind == "rms":
            return F.rms_norm(x, (self.dim,), w, self.eps)
        return F.layer_norm(x, (self.dim,), w, self.bias.to(x.dtype), self.eps)

    def silu(self, x: torch.Tensor) -> torch.Tensor:
        """``silu(self(x))``, fused for RMSNorm."""
        if self.kind == "rms":
            return rms_norm_silu(x, self.weight, self.eps)
        return F.silu(self(x))


class NormAct(nn.Module):
    """Norm over the last axis followed by SiLU (fused for RMSNorm)."""

    def __init__(self, dim: int, kind: str = "rms", eps: float = 1e-4) -> None:
        super().__init__()
        self.norm = Norm(dim, kind, eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm.silu(x)


class ChannelNormAct(NormAct):
    """:class:`NormAct` over the channel axis of an NCHW map (per pixel, as the reference)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # with channels_last memory the NHWC permute is a free view
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class Linear(nn.Linear):
    """``nn.Linear`` that can defer its weight gradient over an unrolled loop and skip the
    zeros of a one-hot input tail.

    See :func:`~.loopgrad.deferred_weight_grads`, which sets :attr:`deferred`, and
    :mod:`.onehot` for ``onehot``.
    """

    deferred = None

    def forward(self, x: torch.Tensor, onehot: OneHot | None = None) -> torch.Tensor:
        if self.deferred is not None:
            return self.deferred(x)
        if onehot is not None:  # made only where the gather pays (WorldModel.onehot)
            return onehot_linear(x, self.weight, self.bias, onehot)
        return super().forward(x)


class Dense(nn.Module):
    """Linear -> Norm -> SiLU."""

    def __init__(self, inp: int, out: int, norm: str = "rms") -> None:
        super().__init__()
        self.linear = Linear(inp, out, bias=False)
        init_linear_(self.linear.weight)
        self.act = NormAct(out, norm)

    def forward(self, x: torch.Tensor, onehot: OneHot | None = None) -> torch.Tensor:
        return self.act(self.linear(x, onehot))


class MLP(nn.Module):
    """Stack of :class:`Dense` layers, optionally followed by a linear output layer."""

    def __init__(self, inp: int, units: int, layers: int, out: int | None = None,
                 norm: str = "rms", outscale: float = 1.0) -> None:
        super().__init__()
        dims = [inp] + [units] * layers
        pairs = zip(dims[:-1], dims[1:], strict=True)
        self.layers = nn.Sequential(*[Dense(a, b, norm) for a, b in pairs])
        self.out = None
        if out is not None:
            self.out = Linear(dims[-1], out)
            init_linear_(self.out.weight, outscale)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, onehot: OneHot | None = None) -> torch.Tensor:
        """``onehot``: where the ones of ``x``'s one-hot tail are, if it has one."""
        for layer in self.layers:
            x, onehot = layer(x, onehot), None
        return self.out(x, onehot) if self.out is not None else x


def block_matmul(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N, g * i) @ block-diagonal (g, i, o) -> (N, g * o), one bmm over the g blocks."""
    n = x.shape[0]
    y = torch.bmm(x.view(n, w.shape[0], -1).transpose(0, 1), w)  # (g, N, o)
    return y.transpose(0, 1).reshape(n, -1)


class BlockLinear(nn.Module):
    """Block-diagonal linear map with ``groups`` independent blocks: (N, in) -> (N, out).

    Like :class:`Linear`, it can defer its weight gradient over an unrolled loop.
    """

    deferred = None

    def __init__(self, inp: int, out: int, groups: int, bias: bool = True) -> None:
        super().__init__()
        self.groups = groups
        self.weight = nn.Parameter(torch.empty(groups, inp // groups, out // groups))
        init_linear_(self.weight)
        self.bias = nn.Parameter(torch.zeros(out)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.deferred is not None:
            return self.deferred(x)
        y = block_matmul(x, self.weight)
        return y + self.bias if self.bias is not None else y


# --------------------------------------------------------------------------- conv nets
def cnn_stages(size: int, mults: tuple[int, ...], min_res: int = 4) -> int:
    """Number of stride-2 stages that take a ``size`` image down to ``min_res``."""
    stages = int(round(math.log2(size / min_res)))
    if 2**stages * min_res != size or stages < 1:
        raise ValueError(f"image size {size} must be {min_res} times a power of two")
    return min(stages, len(mults))


def _scaled_pixels(img: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(N, H, W, C) pixels in [0, 255] -> (N, C, H, W) in [-0.5, 0.5] as a view of NHWC
    memory: channels_last, which the oneDNN convs prefer on CPU."""
    return img.permute(0, 3, 1, 2).to(dtype) * (1.0 / 255.0) - 0.5


_scaled_pixels_compiled = StaticCompiled(_scaled_pixels)


class ConvEncoder(nn.Module):
    """Stride-2 convs with channel norm + SiLU; uint8 NHWC image(s) in, flat features out."""

    def __init__(self, channels: int, size: int, depth: int, mults: tuple[int, ...],
                 kernel: int = 4, norm: str = "rms") -> None:
        super().__init__()
        stages = cnn_stages(size, mults)
        chans = [channels] + [depth * m for m in mults[:stages]]
        pad = (kernel - 1) // 2
        layers: list[nn.Module] = []
        self.out_res = size // 2**stages
        for i, (a, b) in enumerate(zip(chans, chans[1:], strict=False)):
            bottleneck = i == len(chans) - 2 and self.out_res <= 4
            conv = StridedConv2d(a, b, kernel, pad, gemm_wgrad=bottleneck)
            init_linear_(conv.weight)
            layers += [conv, ChannelNormAct(b, norm)]
        self.net = nn.Sequential(*layers)
        self.out_dim = chans[-1] * self.out_res**2

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """img: (N, H, W, C) uint8 or float in [0, 255]."""
        # Scaled in the autocast dtype, which the conv casts to anyway: 2-byte passes
        # instead of float32 ones (34 -> 4 ms per 1024 images in bf16), and one compiled
        # pass for large batches (1 ms).
        dtype = autocast_dtype(img.device.type) or torch.float32
        return self.net(_scaled_pixels_compiled(img, dtype)).flatten(1)


class ConvDecoder(nn.Module):
    """Mirror of :class:`ConvEncoder`: features -> (N, H, W, C) image in [-0.5, 0.5] units."""

    def __init__(self, feat: int, channels: int, size: int, depth: int,
                 mults: tuple[int, ...], kernel: int = 4, norm: str = "rms",
                 channels_last: bool = True) -> None:
        super().__init__()
        stages = cnn_stages(size, mults)
        chans = [depth * m for m in mults[:stages]][::-1]
        self.res = size // 2**stages
        self.chans0 = chans[0]
        self.channels_last = channels_last
        self.inp = nn.Linear(feat, chans[0] * self.res**2)
        init_linear_(self.inp.weight)
        nn.init.zeros_(self.inp.bias)
        pad = (kernel - 1) // 2
        outpad = kernel % 2  # odd kernels need output_padding to exactly double
        layers: list[nn.Module] = []
        outs = chans[1:] + [channels]
        for i, (a, b) in enumerate(zip(chans, outs, strict=False)):
            last = i == len(outs) - 1
            conv = StridedConvTranspose2d(a, b, kernel, pad, outpad, bias=last,
                                          gemm_wgrad=i == 0 and self.res <= 4,
                                          subpixel=last)
            init_linear_(conv.weight)
            layers.append(conv)
            if not last:
                layers.append(ChannelNormAct(b, norm))
            else:
                nn.init.zeros_(conv.bias)
        self.net = nn.Sequential(*layers)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = self.inp(feat).view(-1, self.res, self.res, self.chans0).permute(0, 3, 1, 2)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.net(x).permute(0, 2, 3, 1)  # NHWC
