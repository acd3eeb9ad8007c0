"""The fused RMSNorm+SiLU kernel: compiled and eager versions against autograd's reference."""

from __future__ import annotations

import shutil
import warnings

import pytest
import torch
import torch.nn.functional as F

from microdreamer.agent import kernels

needs_compiler = pytest.mark.skipif(
    shutil.which("c++") is None and shutil.which("g++") is None,
    reason="torch.compile on CPU needs a C++ compiler")


@pytest.fixture
def compiled():
    """Compiled kernels on for one test; the process-wide switch is restored after it."""
    saved = dict(kernels._state)
    kernels.use_compiled(True)
    yield
    kernels._state.update(saved)


def reference(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return F.silu(F.rms_norm(x, (x.shape[-1],), w, 1e-4))


def grads(fn, x: torch.Tensor, w: torch.Tensor, g: torch.Tensor):
    x, w = x.detach().clone().requires_grad_(), w.detach().clone().requires_grad_()
    y = fn(x, w)
    y.backward(g)
    return y.detach(), x.grad, w.grad


def test_eager_kernel_gradcheck():
    # small inputs always take the eager version
    x = torch.randn(5, 7, 6, dtype=torch.float64, requires_grad=True)
    w = torch.rand(6, dtype=torch.float64, requires_grad=True)
    assert x.numel() < kernels.COMPILE_MIN_NUMEL
    assert torch.autograd.gradcheck(lambda a, b: kernels.rms_norm_silu(a, b, 1e-4), (x, w))
    assert torch.allclose(kernels.rms_norm_silu(x, w), reference(x, w))


@needs_compiler
def test_compiled_kernel_matches_reference_fp32(compiled):
    torch.manual_seed(0)
    x, w = torch.randn(27000, 40), 1 + 0.3 * torch.randn(40)
    assert x.numel() >= kernels.COMPILE_MIN_NUMEL
    g = torch.randn(27000, 40)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager warns
        out = grads(lambda a, b: kernels.rms_norm_silu(a, b), x, w, g)
    assert kernels._state["enabled"], "the compiled kernel fell back to eager"
    ref = grads(reference, x, w, g)
    for got, want, name in zip(out, ref, ("y", "dx", "dw"), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4, msg=name)


@needs_compiler
def test_compiled_kernel_channels_last_map_bf16(compiled):
    # the conv nets' case: an NCHW map in channels_last memory, normalised per pixel
    torch.manual_seed(1)
    x = torch.randn(160, 32, 16, 16).contiguous(memory_format=torch.channels_last)
    w, g = 1 + 0.3 * torch.randn(32), torch.randn(160, 16, 16, 32)
    xb = x.bfloat16().contiguous(memory_format=torch.channels_last)

    def per_pixel(a, b):
        return kernels.rms_norm_silu(a.permute(0, 2, 3, 1), b)

    y, dx, dw = grads(per_pixel, xb, w, g.bfloat16())
    assert kernels._state["enabled"], "the compiled kernel fell back to eager"
    assert y.dtype == torch.bfloat16 and y.shape == (160, 16, 16, 32)
    assert dx.dtype == torch.bfloat16 and dx.shape == x.shape
    assert y.numel() >= kernels.COMPILE_MIN_NUMEL
    ry, rdx, rdw = grads(lambda a, b: reference(a.permute(0, 2, 3, 1), b), x, w, g)
    torch.testing.assert_close(y.float(), ry, rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(dx.float(), rdx, rtol=3e-2, atol=3e-2)
    torch.testing.assert_close(dw.float(), rdw, rtol=2e-2, atol=0.5)


def test_compile_failure_falls_back_to_eager_with_a_warning(compiled):
    def broken(*args):
        raise RuntimeError("no C++ compiler found\nmore detail")

    kernels._state.update(fwd=broken, bwd=broken)
    x, w = torch.randn(27000, 40), torch.rand(40) + 0.5
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler found more detail"):
        y = kernels.rms_norm_silu(x, w)
    assert not kernels._state["enabled"]
    torch.testing.assert_close(y, reference(x, w))
