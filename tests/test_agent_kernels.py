"""The compiled kernels (RMSNorm+SiLU, image MSE, StaticCompiled) against eager references."""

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


def image_mse_reference(pred: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    return (pred.float() - (img.float() / 255.0 - 0.5)).square().flatten(1).sum(-1)


@pytest.mark.parametrize("size", [8, 64])  # eager below COMPILE_MIN_NUMEL, compiled above
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_image_mse_matches_autograd(compiled, size, dtype):
    if size == 64 and shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("torch.compile on CPU needs a C++ compiler")
    torch.manual_seed(0)
    img = torch.randint(0, 256, (90, size, size, 3), dtype=torch.uint8)
    pred = (torch.rand(90, size, size, 3) - 0.5).to(dtype).requires_grad_()
    assert (pred.numel() >= kernels.COMPILE_MIN_NUMEL) == (size == 64)
    g = torch.randn(90)
    loss = kernels.image_mse(pred, img)
    (grad,) = torch.autograd.grad(loss, pred, g)
    ref = image_mse_reference(pred, img)
    (ref_grad,) = torch.autograd.grad(ref, pred, g)
    assert loss.dtype == torch.float32 and grad.dtype == dtype
    assert kernels._state["enabled"]
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(grad.float(), ref_grad.float(), rtol=1e-2, atol=1e-2)
    with pytest.raises(ValueError, match="differ"):
        kernels.image_mse(pred[:, :4], img)


def test_static_compiled_only_for_large_inputs_with_eager_fallback(compiled):
    def step(x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x) * 2 + 1

    small, big = torch.randn(10), torch.randn(kernels.COMPILE_MIN_NUMEL)
    fn = kernels.StaticCompiled(step)
    torch.testing.assert_close(fn(small), step(small))
    assert fn.compiled is None  # small inputs never compile

    def broken(*args):
        raise RuntimeError("inductor failed")

    fn.compiled = broken
    with pytest.warns(RuntimeWarning, match="inductor failed"):
        out = fn(big)
    torch.testing.assert_close(out, step(big))
    assert not kernels._state["enabled"]  # every compiled kernel is off from then on
    torch.testing.assert_close(fn(big), step(big))


@needs_compiler
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_compiled_relayouts_equal_eager_and_keep_channels_last(compiled, dtype):
    from microdreamer.agent import convs, nets

    img = torch.randint(0, 256, (96, 64, 64, 3), dtype=torch.uint8)
    assert img.numel() >= kernels.COMPILE_MIN_NUMEL
    got = nets._scaled_pixels_compiled(img, dtype)
    assert got.dtype == dtype and got.is_contiguous(memory_format=torch.channels_last)
    want = img.permute(0, 3, 1, 2).double() / 255 - 0.5
    atol = 1e-6 if dtype == torch.float32 else 2e-3
    torch.testing.assert_close(got.double(), want, rtol=0, atol=atol)
    # the sub-pixel deconv's depth-to-space + bias against oneDNN's transposed conv
    x = torch.randn(96, 8, 32, 32).contiguous(memory_format=torch.channels_last)
    w, b = torch.randn(8, 3, 4, 4), torch.randn(3)
    got = convs.subpixel_conv_transpose(x.to(dtype), w.to(dtype), b.to(dtype))
    assert convs._phases_to_image_compiled.compiled is not None
    assert got.is_contiguous(memory_format=torch.channels_last)
    want = F.conv_transpose2d(x.double(), w.double(), b.double(), 2, 1)
    tol = dict(rtol=0, atol=1e-4) if dtype == torch.float32 else dict(rtol=2e-2, atol=0.1)
    torch.testing.assert_close(got.double(), want, **tol)
