"""The warp's image pyramid: reference pixels worth warping, the query's colours and
gradients per level, and the sharpness measure of Fine's warp gate.

Images are [H,W,C] (channels last) or [1,C,H,W]; depth and alpha [H,W]; K [3,3] in the
COLMAP convention (pixel centres at +0.5).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

#: rendered opacity a reference pixel (and a pixel the warp gate scores) needs
MIN_ALPHA = 0.95
#: relative depth jump to a 4-neighbour that masks a reference pixel (a depth edge)
MAX_DEPTH_EDGE = 0.02
#: reference pixels used per level (the strongest gradients first)
MAX_PIXELS = 30_000
#: a pyramid level whose shorter side is below this carries too little structure
MIN_LEVEL_SIDE = 32


def _to_chw(img: torch.Tensor) -> torch.Tensor:
    return img.permute(2, 0, 1)[None] if img.ndim == 3 else img[None, None]


def _gradients(img: torch.Tensor) -> torch.Tensor:
    """[1,C,H,W] -> central-difference gradients [1,2C,H,W] (d/dx then d/dy per channel)."""
    gx = torch.zeros_like(img)
    gy = torch.zeros_like(img)
    gx[..., 1:-1] = 0.5 * (img[..., 2:] - img[..., :-2])
    gy[..., 1:-1, :] = 0.5 * (img[..., 2:, :] - img[..., :-2, :])
    return torch.cat([gx, gy], dim=1)


def _sharpness(grey: torch.Tensor, ok: torch.Tensor) -> float:
    """Mean squared central-difference gradient (:func:`_with_gradients_hwc`) over the
    variance of a grey image [H,W] on the pixels ``ok`` [H,W] (bool, none on the image's
    border): a contrast-free measure of fine structure."""
    g = _with_gradients_hwc(grey[..., None])  # [H,W,3]: grey, d/dx, d/dy
    m = ok.to(grey.dtype)
    n = float(m.sum())
    e = float(((g[..., 1] ** 2 + g[..., 2] ** 2) * m).sum()) / n
    mean = float((grey * m).sum()) / n
    var = float(((grey - mean) ** 2 * m).sum()) / max(n - 1.0, 1.0)
    return e / max(var, 1e-12)


def sharpness_ratio(query: torch.Tensor, rgb: torch.Tensor, alpha: torch.Tensor, min_alpha: float,
                    min_pixels: int = 50) -> float:
    """How much sharper the query [H,W,C] is than a render of it (rgb [H,W,C], alpha [H,W],
    the same size): the ratio of the two images' :func:`_sharpness` (grey = channel mean)
    on the pixels the render covers (alpha >= min_alpha, 2 px in from the edge of that
    area). Exposure cancels, a small misalignment barely moves it; sensor noise and detail
    the map lacks raise it, blur lowers it. nan when fewer than ``min_pixels`` are covered."""
    cover = (alpha >= min_alpha).float()[None, None]
    # eroded by 2 px: the 5 x 5 mean of the cover is 1 (image borders do not erode)
    ok = F.avg_pool2d(cover, 5, stride=1, padding=2, count_include_pad=False)[0, 0] > 1.0 - 1e-4
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    if int(ok.sum()) < min_pixels:
        return float("nan")
    q = _sharpness(query.float().mean(-1), ok)
    return q / max(_sharpness(rgb.float().mean(-1), ok), 1e-12)


def _downsample(img: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(img, 2, ceil_mode=False)


def _downsample_depth(depth: torch.Tensor, alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth [1,1,H,W] by 2 x 2 blocks: valid only if the block is consistent."""
    d = F.unfold(depth, 2, stride=2)  # [1,4,L]
    a = F.unfold(alpha, 2, stride=2)
    h, w = depth.shape[-2] // 2, depth.shape[-1] // 2
    dmin, dmax = d.min(1).values, d.max(1).values
    ok = (dmin > 0) & ((dmax - dmin) < 0.02 * dmax)
    dd = torch.where(ok, d.mean(1), torch.zeros_like(dmin)).reshape(1, 1, h, w)
    aa = a.min(1).values.reshape(1, 1, h, w)
    return dd, aa


def _sample(img: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear sample [1,C,H,W] at COLMAP pixel coordinates uv [P,2] -> [P,C]."""
    g = torch.stack([uv[:, 0] * (2.0 / width) - 1.0, uv[:, 1] * (2.0 / height) - 1.0], dim=-1)
    return F.grid_sample(img, g[None, :, None, :], mode="bilinear", align_corners=False)[0, :, :, 0].T


@dataclass
class _Level:
    K: torch.Tensor  # [3,3]
    width: int
    height: int
    query: torch.Tensor  # [1,C+2C,H,W]: colours then gradients
    X: torch.Tensor  # [P,3] reference-camera points
    ref: torch.Tensor  # [P,C] reference colours

    @functools.cached_property
    def query_hwc(self) -> torch.Tensor:
        """``query`` channels last [H,W,3C], contiguous (what the compiled kernel reads)."""
        return self.query[0].permute(1, 2, 0).contiguous()


def _top_indices(score: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest entries of score [N] (k < N), in ascending order."""
    if score.device.type == "cpu":  # a partition, O(N): faster than topk on CPU
        part = np.argpartition(-score.numpy(), k - 1)[:k]
        return torch.from_numpy(np.sort(part))
    return score.topk(k, sorted=False).indices.sort().values


def _select_pixels(rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, K: torch.Tensor,
                   max_pixels: int = MAX_PIXELS) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference pixels worth warping (rgb [1,C,H,W], depth and alpha [1,1,H,W]) -> (points
    [P,3] in the reference camera, colours [P,C]), at most ``max_pixels`` of them."""
    _, C, H, W = rgb.shape
    d = depth[0, 0]
    valid = (d > 0) & (alpha[0, 0] >= MIN_ALPHA)
    # depth edges: a relative jump to any 4-neighbour
    dp = F.pad(d[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    jump = torch.maximum(torch.maximum((dp[1:-1, 2:] - d).abs(), (dp[1:-1, :-2] - d).abs()),
                         torch.maximum((dp[2:, 1:-1] - d).abs(), (dp[:-2, 1:-1] - d).abs()))
    valid &= jump < MAX_DEPTH_EDGE * d.clamp_min(1e-6)
    valid[0, :] = valid[-1, :] = False
    valid[:, 0] = valid[:, -1] = False
    idx = valid.reshape(-1).nonzero()[:, 0]
    if idx.numel() > max_pixels:
        # the strongest gradients (|d/dx| + |d/dy| summed over channels), kept in raster order
        g = _gradients(rgb)[0].abs().sum(0)  # [H,W]
        idx = idx[_top_indices(g.reshape(-1)[idx], max_pixels)]
    v = torch.div(idx, W, rounding_mode="floor")
    u = idx % W
    z = d.reshape(-1)[idx]
    x = (u.to(z) + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (v.to(z) + 0.5 - K[1, 2]) / K[1, 1] * z
    X = torch.stack([x, y, z], dim=-1)
    colours = rgb[0].reshape(C, -1)[:, idx].T
    return X, colours


def _downsample_hwc(img: torch.Tensor) -> torch.Tensor:
    """[H,W,C] -> the means of its 2 x 2 blocks [H//2,W//2,C] (an odd last row / column dropped)."""
    h, w = img.shape[0] // 2, img.shape[1] // 2
    a, b = img[0:2 * h:2], img[1:2 * h:2]
    return 0.25 * ((a[:, 0:2 * w:2] + a[:, 1:2 * w:2]) + (b[:, 0:2 * w:2] + b[:, 1:2 * w:2]))


def _with_gradients_hwc(img: torch.Tensor) -> torch.Tensor:
    """[H,W,C] -> [H,W,3C] contiguous: colours, d/dx per channel, d/dy per channel
    (:func:`_gradients`' central differences, channels last)."""
    H, W, C = img.shape
    out = img.new_zeros(H, W, 3 * C)
    out[..., :C] = img
    out[:, 1:-1, C:2 * C] = 0.5 * (img[:, 2:] - img[:, :-2])
    out[1:-1, :, 2 * C:] = 0.5 * (img[2:] - img[:-2])
    return out


def _pyramid(query: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, K: torch.Tensor,
             levels: int, dtype: Optional[torch.dtype] = None, max_pixels: int = MAX_PIXELS) -> list[_Level]:
    """Coarse-to-fine levels of the query [H,W,C] and the render (rgb [H,W,C], depth, alpha
    [H,W]) with K [3,3]; the query's colours and gradients are built in ``dtype`` (default:
    the query's), channels last, and each level's ``query`` is a [1,3C,H,W] view of them
    (``query_hwc`` then costs no copy)."""
    q = query.to(dtype or query.dtype)
    r = _to_chw(rgb)
    dep = depth[None, None]
    al = alpha[None, None]
    out = []
    Kl = K.clone()
    for lvl in range(levels):
        if lvl > 0:
            q, r = _downsample_hwc(q), _downsample(r)
            dep, al = _downsample_depth(dep, al)
            Kl = Kl.clone()
            Kl[:2] *= 0.5  # exact in the COLMAP convention
        H, W = q.shape[:2]
        if lvl > 0 and min(H, W) < MIN_LEVEL_SIDE:
            break
        X, ref = _select_pixels(r, dep, al, Kl, max_pixels)
        out.append(_Level(Kl, W, H, _with_gradients_hwc(q).permute(2, 0, 1)[None], X, ref))
    return out[::-1]  # coarse to fine
