"""The training loss of one step (docs/architecture.md).

loss = (1 - l) L1(rgb') + l (1 - SSIM(rgb')) + w_f L1(F, F_xfeat) + w_s (relative error of
the depth at the scene's 3D points) + w_o mean(1 - alpha) + w_d L1(depth) (where a sensor
depth is valid), l = :data:`~.config.LAMBDA_DSSIM`; rgb' is the render through the view's
learned gain and bias (the exposure model), or the render itself. The feature term is
evaluated on a random subset of the pixels each step: an unbiased estimate of the
full-resolution loss at a fraction of the cost (features are composited only there).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .config import LAMBDA_DSSIM, TrainConfig
from .losses import ssim as fused_ssim
from .targets import TrainView, feature_targets


def sample_feature_pixels(num_pixels: int, fraction: float, generator: torch.Generator,
                          device) -> Tensor:
    """[P] random flat pixel indices (with repetition, at least 64) the feature loss uses."""
    n = max(64, int(num_pixels * fraction))
    return torch.randint(0, num_pixels, (n,), generator=generator).to(device)


def feature_loss(out, view: TrainView, pix: Tensor) -> Tensor:
    """Mean L1 of the rendered features [P,64] at ``pix`` [P] against the XFeat targets."""
    H, W = view.image_u8.shape[:2]
    return (out.features - feature_targets(view, pix, W, H)).abs().mean()


def sparse_depth_loss(out, view: TrainView) -> Optional[Tensor]:
    """Mean relative error of the rendered depth at the view's sparse depth targets
    (opaque pixels only), or None when there are none."""
    if view.sparse_pix is None or not len(view.sparse_pix):
        return None
    d = out.depth.reshape(-1)[view.sparse_pix]
    a = out.alpha.detach().reshape(-1)[view.sparse_pix] > 0.5
    if not a.any():
        return None
    return ((d[a] - view.sparse_depth[a]).abs() / view.sparse_depth[a]).mean()


def sensor_depth_loss(out, view: TrainView) -> Optional[Tensor]:
    """Mean L1 of the rendered depth against the view's sensor depth where both are
    valid, or None when the view has none."""
    if view.depth is None:
        return None
    valid = (view.depth > 0) & (out.alpha.detach() > 0.5)
    if not valid.any():
        return None
    return (out.depth[valid] - view.depth[valid]).abs().mean()


def training_loss(cfg: TrainConfig, out, view: TrainView, rgb: Tensor,
                  pix: Optional[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """(total loss, colour L1, feature L1) of one render ``out`` of ``view``; ``rgb``
    [H,W,3] is the render through the view's exposure, ``pix`` [P] the feature pixels."""
    gt = view.image
    l1 = (rgb - gt).abs().mean()
    loss = (1 - LAMBDA_DSSIM) * l1 + LAMBDA_DSSIM * (1 - fused_ssim(rgb, gt))
    floss = torch.zeros((), device=rgb.device)
    if cfg.feature_weight > 0:
        floss = feature_loss(out, view, pix)
        loss = loss + cfg.feature_weight * floss
    if cfg.sparse_depth_weight > 0:
        sd = sparse_depth_loss(out, view)
        if sd is not None:
            loss = loss + cfg.sparse_depth_weight * sd
    if cfg.opaque_weight > 0:
        loss = loss + cfg.opaque_weight * (1.0 - out.alpha).clamp_min(0).mean()
    if cfg.depth_weight > 0:
        dl = sensor_depth_loss(out, view)
        if dl is not None:
            loss = loss + cfg.depth_weight * dl
    return loss, l1, floss
