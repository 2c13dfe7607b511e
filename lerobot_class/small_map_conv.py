"""A Conv2d whose bf16 weight gradient on small CPU feature maps is one GEMM instead of oneDNN's kernel.

Why: profiling the CPU preset's training step (ResNet-18 at 58x58 crops, batch 128, bf16 autocast) put
~37 % of it in the backward of layer4, whose maps are 2x2: oneDNN's bf16 backward-weights kernel for a
512x512 3x3 convolution there took 15-26 ms, while the same gradient as an im2col + matmul takes ~5 ms.
On larger maps oneDNN is faster, and in fp32 the GEMM never wins on these CPUs, so the GEMM path runs
only for bf16 autocast on the CPU, in training, where the output map has at most `max_output_area`
pixels. Everything else (the forward, the input gradient, every other case) is the stock convolution.
The math is the convolution's own: the gradients match the stock kernel to bf16 rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

DEFAULT_MAX_OUTPUT_AREA = 9  # layer4's maps at the 64x64 preset (2x2) and at 96x96 images (3x3)


def conv_weight_grad_gemm(
    grad_out: Tensor, x: Tensor, kernel_hw: tuple[int, int], stride: tuple[int, int], padding: tuple[int, int]
) -> Tensor:
    """d(loss)/d(weight) of a zero-padded, ungrouped, undilated conv2d as one (O, BHW) @ (BHW, khkwC) matmul.

    The columns are gathered from an NHWC copy of the padded input, so the copy reads C-contiguous runs.
    """
    (kh, kw), (sh, sw), (ph, pw) = kernel_hw, stride, padding
    batch, channels = x.shape[:2]
    out_channels, out_h, out_w = grad_out.shape[1:]
    padded = F.pad(x, (pw, pw, ph, ph)).permute(0, 2, 3, 1).contiguous()  # (B, H + 2ph, W + 2pw, C)
    s_b, s_h, s_w, s_c = padded.stride()
    cols = padded.as_strided(
        (batch, out_h, out_w, kh, kw, channels), (s_b, s_h * sh, s_w * sw, s_h, s_w, s_c)
    ).reshape(batch * out_h * out_w, kh * kw * channels)
    rows = grad_out.permute(0, 2, 3, 1).reshape(-1, out_channels)
    grad = rows.t() @ cols  # (O, kh * kw * C)
    return grad.view(out_channels, kh, kw, channels).permute(0, 3, 1, 2).contiguous()


class _GemmWeightGradConv(torch.autograd.Function):
    """conv2d forward and input gradient by the stock kernels, the weight gradient by `conv_weight_grad_gemm`."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, stride: tuple[int, int], padding: tuple[int, int]) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.padding = stride, padding
        return F.conv2d(x, weight, None, stride, padding)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        x, weight = ctx.saved_tensors
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad_out, x, weight, None, list(ctx.stride), list(ctx.padding), [1, 1], False, [0, 0], 1,
                [True, False, False],
            )[0]  # fmt: skip
        if ctx.needs_input_grad[1]:
            grad_w = conv_weight_grad_gemm(grad_out, x, tuple(weight.shape[-2:]), ctx.stride, ctx.padding)
        return grad_x, grad_w, None, None


class SmallMapConv2d(nn.Conv2d):
    """nn.Conv2d (same parameters and state dict) that takes the GEMM weight-gradient path where it is faster.

    `max_output_area` (pixels of the output map) bounds where that is; 0 turns the path off.
    """

    max_output_area: int = DEFAULT_MAX_OUTPUT_AREA

    @classmethod
    def from_conv(cls, conv: nn.Conv2d) -> SmallMapConv2d:
        """The same convolution, sharing `conv`'s parameters (no re-initialisation: the RNG is not touched)."""
        new = torch.nn.utils.skip_init(
            cls, conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride,
            padding=conv.padding, dilation=conv.dilation, groups=conv.groups, bias=conv.bias is not None,
            padding_mode=conv.padding_mode, device=conv.weight.device, dtype=conv.weight.dtype,
        )  # fmt: skip
        new.weight = conv.weight
        new.bias = conv.bias
        return new

    def _gemm_path(self, x: Tensor) -> bool:
        if not (
            x.device.type == "cpu"
            and torch.is_grad_enabled()
            and self.weight.requires_grad
            and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16
            and self.bias is None
            and self.groups == 1
            and self.dilation == (1, 1)
            and self.padding_mode == "zeros"
            and not isinstance(self.padding, str)
        ):
            return False
        (kh, kw), (sh, sw), (ph, pw) = self.kernel_size, self.stride, self.padding
        out_h = (x.shape[-2] + 2 * ph - kh) // sh + 1
        out_w = (x.shape[-1] + 2 * pw - kw) // sw + 1
        return out_h * out_w <= self.max_output_area

    def forward(self, x: Tensor) -> Tensor:
        if self._gemm_path(x):
            bf16 = torch.bfloat16
            return _GemmWeightGradConv.apply(x.to(bf16), self.weight.to(bf16), self.stride, self.padding)
        return super().forward(x)
