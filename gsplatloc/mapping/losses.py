"""Training losses: a fused SSIM (the 3DGS D-SSIM term), and the exposure-aligned error
of a render (:func:`aligned_mse`).

``ssim`` computes the same value as ``kornia.metrics.ssim(x, y, 11).mean()`` (11-tap
Gaussian window, sigma 1.5, reflect padding, C1 = 0.01^2, C2 = 0.03^2, eps 1e-12) for
images in [0, 1], to float rounding, but filters all five moments (x, y, x^2, y^2, xy)
as one 15-channel image with one padding and two depthwise convolutions, instead of ten
convolutions and ten paddings (kornia's path when gradients are recorded); on CPU a
compiled kernel computes the same (``csrc/ssim_cpu.cpp``, see :func:`ssim`).
"""
from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["ssim", "gaussian_window", "aligned_mse", "psnr_and_aligned"]


def aligned_mse(render: Tensor, image: Tensor) -> float:
    """Mean squared error of ``render`` [P,C] against ``image`` [P,C] after the least-squares
    gain and bias per channel (image ~ gain * render + bias): how well a render explains an
    image with that image's exposure and white balance factored out."""
    a, b = render.double(), image.double()
    am, bm = a.mean(0), b.mean(0)
    gain = ((a - am) * (b - bm)).sum(0) / ((a - am) ** 2).sum(0).clamp_min(1e-12)
    return float(((gain * (a - am) + bm - b) ** 2).mean())


def psnr_and_aligned(render: Tensor, image: Tensor) -> tuple[float, float]:
    """(PSNR, aligned PSNR) in dB of ``render`` [P,C] against ``image`` [P,C], values in
    [0, 1]: the plain one, and the one after :func:`aligned_mse`'s gain and bias per
    channel (the render's photometry with the image's exposure factored out)."""
    a, b = render.double(), image.double()
    mse = float(((a - b) ** 2).mean())
    return -10.0 * math.log10(max(mse, 1e-10)), -10.0 * math.log10(max(aligned_mse(a, b), 1e-10))


_C1 = 0.01 ** 2
_C2 = 0.03 ** 2
_EPS = 1e-12


@functools.lru_cache(maxsize=8)
def _window(size: int, sigma: float, dtype: torch.dtype, device: str) -> Tensor:
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-x * x / (2.0 * sigma * sigma))
    return (g / g.sum()).to(dtype=dtype, device=device)


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float32, device="cpu") -> Tensor:
    """[size] normalised 1-D Gaussian window (kornia's ``get_gaussian_kernel1d``)."""
    return _window(int(size), float(sigma), dtype, str(device))


def _blur(t: Tensor, k: Tensor) -> Tensor:
    """Separable Gaussian filter of every channel of t [1,M,H,W], reflect-padded, same size."""
    m, r = t.shape[1], k.numel() // 2
    t = F.pad(t, (r, r, r, r), mode="reflect")
    t = F.conv2d(t, k.view(1, 1, 1, -1).expand(m, 1, 1, -1), groups=m)
    return F.conv2d(t, k.view(1, 1, -1, 1).expand(m, 1, -1, 1), groups=m)


def ssim(x: Tensor, y: Tensor, window: int = 11, backend: str = "auto") -> Tensor:
    """Mean SSIM of two images x, y [H,W,C] (values in [0,1]); differentiable in both.

    The image must be larger than ``window // 2`` in both directions (reflect padding).
    ``backend``: "torch" (:func:`_ssim_torch`, the reference), "cpp" (the compiled kernel
    ``csrc/ssim_cpu.cpp``: CPU, x the only input with a gradient) or "auto" (cpp where it
    applies and the compiled backend loads; several times faster than the PyTorch path).
    """
    if x.shape != y.shape or x.dim() != 3:
        raise ValueError(f"ssim needs two [H,W,C] images of one shape, got {tuple(x.shape)}, {tuple(y.shape)}")
    if min(x.shape[0], x.shape[1]) <= window // 2:
        raise ValueError(f"ssim: the image ({x.shape[1]}x{x.shape[0]}) must be larger than window // 2 = "
                         f"{window // 2}")
    from .kernels import ssim_cpp
    from ..compiled import use_compiled

    usable = (x.device.type == "cpu" and y.device.type == "cpu" and x.dtype == y.dtype
              and x.dtype in (torch.float32, torch.float64) and not (y.requires_grad and torch.is_grad_enabled()))
    compiled = use_compiled(backend, usable, "ssim backend 'cpp' needs float CPU images of one dtype and no "
                            "gradient for y")
    k = gaussian_window(window, 1.5, x.dtype, x.device)
    return ssim_cpp(x, y, k) if compiled else _ssim_torch(x, y, k)


def _ssim_torch(x: Tensor, y: Tensor, k: Tensor) -> Tensor:
    """The PyTorch SSIM (window k [K]): the five moments blurred as one image."""
    c = x.shape[2]
    a, b = x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None]
    mu1, mu2, e11, e22, e12 = _blur(torch.cat([a, b, a * a, b * b, a * b], 1), k).split(c, 1)
    mu11, mu22, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    num = (2.0 * mu12 + _C1) * (2.0 * (e12 - mu12) + _C2)
    den = (mu11 + mu22 + _C1) * ((e11 - mu11) + (e22 - mu22) + _C2)
    return (num / (den + _EPS)).mean()
