"""Compiled kernel of the training loss (``mapping/csrc``): SSIM with its backward. The
PyTorch reference path is in :func:`gsplatloc.mapping.losses.ssim`."""
from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ..compiled import extension


class _SsimCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y, window):
        value, blurred = extension().ssim_forward(x, y, window)
        ctx.save_for_backward(x, y, window, blurred)
        return value

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, y, window, blurred = ctx.saved_tensors
        return extension().ssim_backward(x, y, window, blurred, float(grad)), None, None


def ssim_cpp(x: Tensor, y: Tensor, window: Tensor) -> Tensor:
    """Mean SSIM of two images x, y [H,W,C] (CPU, float32 or float64, one dtype) with the
    1-D Gaussian ``window`` [K] (odd K); differentiable in x only (y is the target)."""
    return _SsimCpp.apply(x.contiguous(), y.detach().contiguous(), window.to(x.dtype).contiguous())
