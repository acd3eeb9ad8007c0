"""Fused kernels for the update's hottest elementwise work, each with its backward.

``rms_norm_silu``: every dense and conv layer of the reference ends in RMSNorm + SiLU.
Autograd's decomposed version makes ~20 passes over the activations; on the conv feature
maps (a 1024x32x32x32 map per layer at batch 16x64) that cost more than the convs
themselves. Two versions:

* eager: an autograd function with a hand-written backward (~8 passes), always available;
* compiled: the same maths as two ``torch.compile``d functions (forward, backward), which
  inductor fuses into one or two kernels each, computing in float32 inside. Measured on the
  dev CPU (fwd+bwd, 1 thread, a training run on the other core): 3.3-4.1x faster than eager
  on (1M, 32) maps, 1.7-3.4x on (512k, 64), 1.6-1.9x on (16k, 512), bf16 and float32;
  a whole update at sheeprl's S dimensions (2 threads) 1.16x in bf16 (1.83 -> 1.58 s),
  1.07x in float32.

``image_mse``: the decoder's per-sample squared error against the uint8 image, without
materialising the float target (autograd's version: 104 ms forward and backward on a
1024x64x64x3 batch, 2 threads).

The compiled versions are used for tensors of at least :data:`COMPILE_MIN_NUMEL` elements
once :func:`use_compiled` enabled them (the agent does, by ``AgentConfig.fused_norm``). They
compile on first use (a few seconds per dtype; shapes are dynamic) and need what inductor
needs (a C++ compiler on CPU, Triton on CUDA); if compiling fails, a warning names the
reason and the eager versions are used from then on.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

# Only large tensors take the compiled kernels. Their shapes are dynamic, so inductor cannot
# size its OpenMP regions and runs every call in parallel; when other processes share the
# cores (env workers, a second run) each region's barrier waits for a descheduled thread:
# measured on 2 busy cores, a model with 1e5-element activations went from 0.15 to 5.3 s
# per update. Eager ops stay single-threaded on small tensors. Small calls also gain little
# from fusion, and a policy step (one env) would need a compile of its own.
COMPILE_MIN_NUMEL = 1 << 20

_state: dict[str, object] = {"enabled": False, "fwd": None, "bwd": None,
                             "mse_fwd": None, "mse_bwd": None}


def _forward_math(x: torch.Tensor, w: torch.Tensor, eps: float
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Output, the (N, 1) float32 inverse RMS and, for 16-bit inputs, the sigmoid.

    The sigmoid's exp is most of these kernels' time; for bf16 maps keeping it (2 bytes per
    element) beats recomputing it in the backward (fwd+bwd of a (1M, 32) map: 36 -> 29 ms);
    in float32 the extra 4-byte pass costs what the exp saves, so it is recomputed.
    """
    xf = x.float()
    r = torch.rsqrt(xf.square().mean(-1, keepdim=True) + eps)
    u = xf * r * w.float()
    s = torch.sigmoid(u)
    return (u * s).to(x.dtype), r, (None if x.dtype == torch.float32 else s.to(x.dtype))


def _backward_math(g: torch.Tensor, x: torch.Tensor, r: torch.Tensor, w: torch.Tensor,
                   s: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Input gradient and the float32 per-row terms of the weight gradient (sum over rows).

    ``s``: the forward's sigmoid where it kept one. The row sum is left to aten: fused with
    the per-row reductions, inductor wrote a float32 copy of the map and then summed it
    slowly (1.4-2.5x slower on the conv maps in all).
    """
    n = x.float() * r
    wf = w.float()
    u = n * wf
    s = torch.sigmoid(u) if s is None else s.float()
    gu = g.float() * s * (1.0 + u * (1.0 - s))  # d silu(u) / du
    gn = gu * wf
    m = (gn * n).mean(-1, keepdim=True)
    return ((gn - n * m) * r).to(x.dtype), gu * n


def use_compiled(enabled: bool) -> None:
    """Turn the compiled kernels on or off for this process (compiled lazily, on first use)."""
    _state["enabled"] = bool(enabled)


def _compiled_ready() -> bool:
    """Whether the compiled kernels are on; wraps them with torch.compile on first use."""
    if not _state["enabled"]:
        return False
    if _state["fwd"] is None:
        for key, fn in (("fwd", _forward_math), ("bwd", _backward_math),
                        ("mse_fwd", _mse_forward_math), ("mse_bwd", _mse_backward_math)):
            _state[key] = torch.compile(fn, dynamic=True, fullgraph=True)
    return True


def _compile_for(*tensors: torch.Tensor) -> bool:
    """Whether a call on ``tensors`` takes its compiled version: one of them is large
    (:data:`COMPILE_MIN_NUMEL`), we are not inside an outer compile (which fuses the eager
    version itself), and the compiled kernels are on."""
    return (max(t.numel() for t in tensors) >= COMPILE_MIN_NUMEL
            and not torch.compiler.is_compiling() and _compiled_ready())


def _disable(err: Exception) -> None:
    reason = " ".join(str(err).split())[:300]
    warnings.warn(f"a compiled kernel failed ({type(err).__name__}: {reason}); "
                  "using the eager versions from now on. Set AgentConfig.fused_norm=False to "
                  "skip the attempt.", RuntimeWarning, stacklevel=3)
    _state["enabled"] = False


def _column_sum(p: torch.Tensor) -> torch.Tensor:
    """``p.sum(0)`` of an (R, C) map, summed as (R/k, k*C) rows first: aten's column sum
    vectorises over the row, and 24-64 wide rows ran at a third to two thirds of the
    speed (a (1M, 24) float32 map: 8.8 -> 2.7 ms)."""
    rows, c = p.shape
    k = 1
    while k * c < 512 and rows % (2 * k) == 0:
        k *= 2
    return p.reshape(rows // k, k * c).sum(0).view(k, c).sum(0)


class _CompiledRMSNormSiLU(torch.autograd.Function):
    """2-D input (N, C); saves x, the (N, 1) float32 inverse RMS and the 16-bit sigmoid."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, eps: float) -> torch.Tensor:
        # plain detached tensors: dynamo guards on parameters, views and requires_grad
        # would otherwise recompile per layer
        x, w = x.detach(), w.detach()
        y, r, s = _state["fwd"](x, w, eps)
        ctx.save_for_backward(x, r, w, s)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        x, r, w, s = ctx.saved_tensors
        g = g.detach().contiguous()
        gx = None
        if _state["enabled"]:
            try:
                gx, gw_rows = _state["bwd"](g, x, r, w, s)
            except Exception as err:  # noqa: BLE001 - a compile failure falls back to eager
                _disable(err)
        if gx is None:
            gx, gw_rows = _backward_math(g, x, r, w, s)
        return gx, _column_sum(gw_rows).to(w.dtype), None


class _EagerRMSNormSiLU(torch.autograd.Function):
    """Any shape; saves the normalised input and does ~8 passes."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, eps: float) -> torch.Tensor:
        c = x.shape[-1]
        r = torch.linalg.vector_norm(x, 2, -1, keepdim=True).square_().div_(c).add_(eps)
        r = r.rsqrt_()
        n = x * r
        ctx.save_for_backward(n, r, w)
        return F.silu(n * w)

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        n, r, w = ctx.saved_tensors
        c = n.shape[-1]
        gu = torch.ops.aten.silu_backward(g, n * w)
        gw = torch.linalg.vecdot(gu.reshape(-1, c), n.reshape(-1, c), dim=0)
        gn = gu.mul_(w)
        m = torch.linalg.vecdot(gn, n, dim=-1).unsqueeze(-1).div_(c)
        return gn.addcmul_(n, m, value=-1).mul_(r), gw, None


def rms_norm_silu(x: torch.Tensor, weight: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """``silu(rms_norm(x, weight))`` over the last axis, fused (see the module docstring)."""
    w = weight.to(x.dtype)
    if _compile_for(x):
        c = x.shape[-1]
        flat = x.reshape(-1, c)  # a view for contiguous and channels_last-permuted maps
        try:
            return _CompiledRMSNormSiLU.apply(flat, w, eps).view(x.shape)
        except Exception as err:  # noqa: BLE001 - any compile failure falls back to eager
            _disable(err)
    return _EagerRMSNormSiLU.apply(x, w, eps)


def _mse_forward_math(pred: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    d = pred.float() - (img.float() / 255.0 - 0.5)
    return d.square().sum(-1)


def _mse_backward_math(g: torch.Tensor, pred: torch.Tensor, img: torch.Tensor
                       ) -> torch.Tensor:
    d = pred.float() - (img.float() / 255.0 - 0.5)
    return (2.0 * g.unsqueeze(-1) * d).to(pred.dtype)


class _ImageMSE(torch.autograd.Function):
    """(N, D) prediction and uint8 image -> (N,) summed squared error; saves both inputs."""

    @staticmethod
    def forward(ctx, pred: torch.Tensor, img: torch.Tensor, compiled: bool) -> torch.Tensor:
        pred = pred.detach()
        ctx.save_for_backward(pred, img)
        ctx.compiled = compiled
        fwd = _state["mse_fwd"] if compiled else _mse_forward_math
        return fwd(pred, img)

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        pred, img = ctx.saved_tensors
        g = g.detach().float().contiguous()
        if ctx.compiled and _state["enabled"]:
            try:
                return _state["mse_bwd"](g, pred, img), None, None
            except Exception as err:  # noqa: BLE001 - a compile failure falls back to eager
                _disable(err)
        return _mse_backward_math(g, pred, img), None, None


def image_mse(pred: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Per-sample ``sum((pred - (img / 255 - 0.5))**2)``: pred (N, ...) in [-0.5, 0.5] pixel
    units (any float dtype), img of the same shape, uint8 (or float in [0, 255]); returns
    float32 (N,)."""
    if pred.shape != img.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and image {tuple(img.shape)} differ")
    n = pred.shape[0]
    pred, img = pred.reshape(n, -1), img.reshape(n, -1)
    if _compile_for(pred):
        try:
            return _ImageMSE.apply(pred, img, True)
        except Exception as err:  # noqa: BLE001 - any compile failure falls back to eager
            _disable(err)
    return _ImageMSE.apply(pred, img, False)


class StaticCompiled:
    """``fn`` compiled for static shapes on its first large call, eager otherwise.

    For no-grad work over fixed-size batches: whole steps (the imagination step: 1024
    states at batch 16x64), where inductor fuses the elementwise ops between the GEMMs, and
    strided relayouts of large maps, which it does in one pass. "Large" means a tensor
    argument of :data:`COMPILE_MIN_NUMEL` elements or more, for the reason given there;
    each new shape (and non-tensor argument) compiles once (seconds). A compile failure
    warns and switches all compiled kernels off.
    """

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.compiled: Callable[..., Any] | None = None

    def __call__(self, *args: Any) -> Any:
        if _compile_for(*[a for a in args if isinstance(a, torch.Tensor)]):
            if self.compiled is None:
                # one graph per bound object (dynamo guards on it) and shape: a process
                # that builds many agents (a benchmark, a sweep) would pass the default 8
                config = torch._dynamo.config
                name = "recompile_limit" if hasattr(config, "recompile_limit") \
                    else "cache_size_limit"
                setattr(config, name, max(getattr(config, name), 64))
                self.compiled = torch.compile(self.fn, dynamic=False)
            try:
                return self.compiled(*args)
            except Exception as err:  # noqa: BLE001 - any compile failure falls back to eager
                _disable(err)
        return self.fn(*args)
