"""Stride-2 convs and transposed convs of the image encoder and decoder, with CPU shortcuts.

Two places where oneDNN (PyTorch's CPU conv library) is far from the machine's speed get
an exact reformulation, each switched on per layer where it was measured to pay (dev CPU,
2 threads, batch 1024 of 64x64 images):

* ``gemm_wgrad``: the bf16 weight gradient of the 4x4 bottleneck layers as one GEMM over
  im2col patches. oneDNN took 49 ms per layer at sheeprl's S size against 9-15 ms for the
  forward; patches + GEMM take 19 ms. At 8x8 and above oneDNN is faster.
* ``subpixel``: the forward of the final transposed conv, which writes the 3 image
  channels, as a stride-1 2x2 conv to 4x the channels followed by depth-to-space
  ("sub-pixel convolution"). oneDNN's 3-channel output ran at 50 GFLOP/s in float32
  (48.6 ms at XS size, 63 ms at S); the sub-pixel form takes 21 and 26 ms. Its backward
  stays with oneDNN, which is faster there.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .kernels import StaticCompiled, _column_sum
from .runtime import autocast_dtype


def _patches(x: torch.Tensor, kernel: int, pad: int) -> torch.Tensor:
    """im2col of a stride-2 conv: (N, C, H, W) -> (N * Ho * Wo, kernel^2 * C), (ky, kx, c)."""
    n, c, h, w = x.shape
    xp = F.pad(x.permute(0, 2, 3, 1), (0, 0, pad, pad, pad, pad)).contiguous()
    ho, wo = (h + 2 * pad - kernel) // 2 + 1, (w + 2 * pad - kernel) // 2 + 1
    sn, sh, sw, sc = xp.stride()
    view = xp.as_strided((n, ho, wo, kernel, kernel, c), (sn, 2 * sh, 2 * sw, sh, sw, sc))
    return view.reshape(n * ho * wo, kernel * kernel * c)


def _phases_to_image(y: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Depth-to-space of the sub-pixel conv's (N, (py, px, co), h + 1, w + 1) output, with
    the bias: (N, co, 2h, 2w), channels_last."""
    n, c4, h1, w1 = y.shape
    cout = c4 // 4
    y = y.permute(0, 2, 3, 1).reshape(n, h1, w1, 2, 2, cout)
    y = y.permute(0, 1, 3, 2, 4, 5).reshape(n, 2 * h1, 2 * w1, cout)[:, 1:-1, 1:-1]
    return (y + b).permute(0, 3, 1, 2)  # the add makes it contiguous NHWC


# Two strided passes in eager (21 ms in bf16, 10 in float32 on 1024 64x64 images); one
# compiled pass takes 9 and 4 ms.
_phases_to_image_compiled = StaticCompiled(_phases_to_image)


def subpixel_conv_transpose(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None
                            ) -> torch.Tensor:
    """``conv_transpose2d(x, w, b, stride=2, padding=1)`` for 4x4 kernels, computed as a
    2x2 conv to the 4 output phases and a depth-to-space; channels_last output."""
    cin, cout = w.shape[:2]
    # tap ky = 2 * dy + py of the 4x4 kernel serves output phase py with input offset dy
    taps = w.view(cin, cout, 2, 2, 2, 2).flip(2, 4)  # (ci, co, dy, py, dx, px)
    w2 = taps.permute(3, 5, 1, 0, 2, 4).reshape(4 * cout, cin, 2, 2)
    y = F.conv2d(x, w2, padding=1)  # (N, (py, px, co), h + 1, w + 1)
    return _phases_to_image_compiled(y, y.new_zeros(cout) if b is None else b)


class _StridedConv(torch.autograd.Function):
    """Stride-2 conv (or transposed conv) with the shortcuts of the module docstring."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None,
                transposed: bool, pad: int, outpad: int, gemm_wgrad: bool, subpixel: bool
                ) -> torch.Tensor:
        if subpixel:
            y = subpixel_conv_transpose(x, w, b)
        elif transposed:
            y = F.conv_transpose2d(x, w, b, 2, pad, outpad)
        else:
            y = F.conv2d(x, w, b, 2, pad)
        ctx.save_for_backward(x, w)
        ctx.conf = (transposed, pad, outpad, gemm_wgrad, b is not None)
        return y

    @staticmethod
    def backward(ctx, gy: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, w = ctx.saved_tensors
        transposed, pad, outpad, gemm_wgrad, has_bias = ctx.conf
        mask = [ctx.needs_input_grad[0], not gemm_wgrad, False]
        gx = gw = None
        if any(mask):
            gx, gw, _ = torch.ops.aten.convolution_backward(
                gy, x, w, None, [2, 2], [pad, pad], [1, 1], transposed, [outpad, outpad], 1,
                mask)
        # a plain sum: oneDNN's bias gradient of the 3-channel image took 20 of 35 ms (bf16);
        # in float32 as rows of an NHWC map (1.3 ms against 5.2 for 1024 64x64 images)
        gb = None
        if has_bias:
            rows = gy.permute(0, 2, 3, 1)
            gb = (_column_sum(rows.reshape(-1, gy.shape[1]))
                  if gy.dtype == torch.float32 and rows.is_contiguous() else gy.sum((0, 2, 3)))
        if gemm_wgrad:
            k = w.shape[-1]
            if transposed:  # w (Cin, Cout, k, k): input pixels against patches of gy
                cin, cout = w.shape[:2]
                rows = x.permute(0, 2, 3, 1).reshape(-1, cin)
                gw = (rows.t() @ _patches(gy, k, pad)).view(cin, k, k, cout)
            else:  # w (Cout, Cin, k, k): output gradients against patches of x
                cout, cin = w.shape[:2]
                rows = gy.permute(0, 2, 3, 1).reshape(-1, cout)
                gw = (rows.t() @ _patches(x, k, pad)).view(cout, k, k, cin)
            gw = gw.permute(0, 3, 1, 2).contiguous()
        return gx, gw, gb, None, None, None, None, None


def _strided_forward(conv: nn.Conv2d | nn.ConvTranspose2d, x: torch.Tensor,
                     gemm_wgrad: bool, subpixel: bool) -> torch.Tensor:
    transposed = isinstance(conv, nn.ConvTranspose2d)
    outpad = conv.output_padding[0] if transposed else 0
    dtype = autocast_dtype(x.device.type) or x.dtype
    on_cpu = x.device.type == "cpu"
    gemm_wgrad = (gemm_wgrad and on_cpu and dtype == torch.bfloat16
                  and torch.is_grad_enabled() and conv.weight.requires_grad)
    subpixel = (subpixel and on_cpu and transposed and conv.kernel_size == (4, 4)
                and conv.padding == (1, 1) and outpad == 0)
    if not (gemm_wgrad or subpixel):
        return F.conv_transpose2d(x, conv.weight, conv.bias, 2, conv.padding, outpad) \
            if transposed else F.conv2d(x, conv.weight, conv.bias, 2, conv.padding)
    b = None if conv.bias is None else conv.bias.to(dtype)
    with torch.autocast(x.device.type, enabled=False):
        return _StridedConv.apply(x.to(dtype), conv.weight.to(dtype), b, transposed,
                                  conv.padding[0], outpad, gemm_wgrad, subpixel)


class StridedConv2d(nn.Conv2d):
    """Stride-2 conv; ``gemm_wgrad`` for the bottleneck layer (module docstring)."""

    def __init__(self, inp: int, out: int, kernel: int, pad: int,
                 gemm_wgrad: bool = False) -> None:
        super().__init__(inp, out, kernel, 2, pad, bias=False)
        self.gemm_wgrad = gemm_wgrad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _strided_forward(self, x, self.gemm_wgrad, False)


class StridedConvTranspose2d(nn.ConvTranspose2d):
    """Stride-2 transposed conv; ``gemm_wgrad`` for the bottleneck layer, ``subpixel`` for
    the final image layer (module docstring)."""

    def __init__(self, inp: int, out: int, kernel: int, pad: int, outpad: int, bias: bool,
                 gemm_wgrad: bool = False, subpixel: bool = False) -> None:
        super().__init__(inp, out, kernel, 2, pad, outpad, bias=bias)
        self.gemm_wgrad, self.subpixel = gemm_wgrad, subpixel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _strided_forward(self, x, self.gemm_wgrad, self.subpixel)
