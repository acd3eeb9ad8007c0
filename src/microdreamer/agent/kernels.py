"""Fused ``silu(rms_norm(x) * w)``: the agent's hottest elementwise op, with its backward.

Every dense and conv layer of the reference ends in RMSNorm + SiLU. Autograd's decomposed
version makes ~20 passes over the activations; on the conv feature maps (a 1024x32x32x32
map per layer at batch 16x64) that cost more than the convs themselves. Two versions:

* eager: an autograd function with a hand-written backward (~8 passes), always available;
* compiled: the same maths as two ``torch.compile``d functions (forward, backward), which
  inductor fuses into one or two kernels each, computing in float32 inside. Measured on the
  dev CPU (fwd+bwd, 1 thread, a training run on the other core): 3.3-4.1x faster than eager
  on (1M, 32) maps, 1.7-3.4x on (512k, 64), 1.6-1.9x on (16k, 512), bf16 and float32;
  a whole update at sheeprl's S dimensions (2 threads) 1.16x in bf16 (1.83 -> 1.58 s),
  1.07x in float32.

The compiled version is used for tensors of at least :data:`COMPILE_MIN_NUMEL` elements
once :func:`use_compiled` enabled it (the agent does, by ``AgentConfig.fused_norm``). It
compiles on first use (a few seconds per dtype; shapes are dynamic) and needs what
inductor needs (a C++ compiler on CPU, Triton on CUDA); if compiling fails, a warning
names the reason and the eager version is used from then on.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F

# Only large tensors take the compiled kernel. Its shapes are dynamic, so inductor cannot
# size its OpenMP regions and runs every call in parallel; when other processes share the
# cores (env workers, a second run) each region's barrier waits for a descheduled thread:
# measured on 2 busy cores, a 1e5-element model went from 0.15 to 5.3 s per update. Eager
# ops stay single-threaded on small tensors. Small calls also gain little from fusion, and
# a policy step (one env) would need a compile of its own.
COMPILE_MIN_NUMEL = 1 << 20

_state: dict[str, object] = {"enabled": False, "fwd": None, "bwd": None}


def _forward_math(x: torch.Tensor, w: torch.Tensor, eps: float
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    xf = x.float()
    r = torch.rsqrt(xf.square().mean(-1, keepdim=True) + eps)
    return F.silu(xf * r * w.float()).to(x.dtype), r


def _backward_math(g: torch.Tensor, x: torch.Tensor, r: torch.Tensor, w: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Input gradient and the float32 per-row terms of the weight gradient (sum over rows).

    The row sum is left to aten: fused with the per-row reductions, inductor wrote a float32
    copy of the map and then summed it slowly (1.4-2.5x slower on the conv maps in all).
    """
    n = x.float() * r
    wf = w.float()
    u = n * wf
    s = torch.sigmoid(u)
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
        _state["fwd"] = torch.compile(_forward_math, dynamic=True, fullgraph=True)
        _state["bwd"] = torch.compile(_backward_math, dynamic=True, fullgraph=True)
    return True


def _disable(err: Exception) -> None:
    reason = " ".join(str(err).split())[:300]
    warnings.warn(f"the compiled RMSNorm+SiLU kernel failed ({type(err).__name__}: {reason}); "
                  "using the eager version from now on. Set AgentConfig.fused_norm=False to "
                  "skip the attempt.", RuntimeWarning, stacklevel=3)
    _state["enabled"] = False


class _CompiledRMSNormSiLU(torch.autograd.Function):
    """2-D input (N, C); saves x and the (N, 1) float32 inverse RMS."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, eps: float) -> torch.Tensor:
        # plain detached tensors: dynamo guards on parameters, views and requires_grad
        # would otherwise recompile per layer
        x, w = x.detach(), w.detach()
        y, r = _state["fwd"](x, w, eps)
        ctx.save_for_backward(x, r, w)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        x, r, w = ctx.saved_tensors
        g = g.detach().contiguous()
        gx = None
        if _state["enabled"]:
            try:
                gx, gw_rows = _state["bwd"](g, x, r, w)
            except Exception as err:  # noqa: BLE001 - a compile failure falls back to eager
                _disable(err)
        if gx is None:
            gx, gw_rows = _backward_math(g, x, r, w)
        return gx, gw_rows.sum(0).to(w.dtype), None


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
    # inside a torch.compile'd update the outer compile fuses this op itself
    if (x.numel() >= COMPILE_MIN_NUMEL and not torch.compiler.is_compiling()
            and _compiled_ready()):
        c = x.shape[-1]
        flat = x.reshape(-1, c)  # a view for contiguous and channels_last-permuted maps
        try:
            return _CompiledRMSNormSiLU.apply(flat, w, eps).view(x.shape)
        except Exception as err:  # noqa: BLE001 - any compile failure falls back to eager
            _disable(err)
    return _EagerRMSNormSiLU.apply(x, w, eps)
