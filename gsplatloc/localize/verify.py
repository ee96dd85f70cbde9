"""Photometric verification: the NCC of the grey query and a low-resolution render at a
pose, over the pixels the map covers and the query has content in."""
from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import resize_intrinsics
from .result import StageTimer

#: the verification render's size as a fraction of the query's
VERIFY_SCALE = 0.25
#: a refinement step is refused when it lowers the verification NCC by more than this
NCC_DROP_TOLERANCE = 0.02
#: fewer rendered pixels than this (alpha and depth valid) and a render is not scored / matched
MIN_VALID_PIXELS = 50
#: smallest side of a low-resolution render
MIN_RENDER_SIDE = 16
#: local grey-level deviation below which a query pixel counts as blank (half a grey level)
CONTENT_MIN_STD = 0.5 / 255.0


def scaled_size(width: int, height: int, scale: float, min_side: int = MIN_RENDER_SIDE) -> tuple[int, int]:
    """(width, height) times ``scale``, rounded, each at least ``min_side``."""
    return max(min_side, round(width * scale)), max(min_side, round(height * scale))


def query_content_mask(grey: torch.Tensor, window: int = 5, min_std: float = CONTENT_MIN_STD) -> torch.Tensor:
    """[H,W] bool: pixels whose ``window`` x ``window`` neighbourhood in the grey image
    [H,W] (0..1) varies by more than ``min_std``; flat fills (constant grey of a truncated
    decode, saturated or black areas) are False."""
    x = grey[None, None].float()
    pad = window // 2
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    mean = F.avg_pool2d(xp, window, stride=1)
    var = (F.avg_pool2d(xp * xp, window, stride=1) - mean * mean).clamp_min(0)
    return (var.sqrt() > min_std)[0, 0]


class Verification:
    """:meth:`verify` for the :class:`~gsplatloc.localize.Localizer` (needs its ``_render``)."""

    def verify(self, image: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, timer: StageTimer) -> float:
        """Zero-mean NCC between the grey query (RGB uint8 [H,W,3], K [3,3]) and a grey
        render at (R, t) at :data:`VERIFY_SCALE`; -1 when too few pixels take part."""
        return self.verify_scales(image, R, t, K, timer)[0]

    def verify_scales(self, image: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                      timer: StageTimer) -> tuple[float, float]:
        """(NCC at :data:`VERIFY_SCALE`, NCC at half of it) from one render, as :meth:`verify`."""
        import cv2

        t0 = time.perf_counter()
        H, W = image.shape[:2]
        w, h = scaled_size(W, H, VERIFY_SCALE)
        out = self._render(R, t, resize_intrinsics(K, W, H, w, h), w, h, features=False)
        timer.add("render", t0)
        q = torch.from_numpy(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)).float().mean(-1) / 255.0
        r = out.rgb.clamp(0, 1).mean(-1).cpu()
        # only where the render covers the view AND the query has content: a blank part of
        # the query (a grey-filled partial decode, a lens cap) must not take part at all
        valid = (out.alpha.cpu() > 0.5) & query_content_mask(q)
        full = _ncc(q, r, valid)
        half = _ncc(*(F.avg_pool2d(x[None, None].float(), 2)[0, 0] for x in (q, r)),
                    F.avg_pool2d(valid[None, None].float(), 2)[0, 0] > 0.99, MIN_VALID_PIXELS // 4)
        return full, half


def _ncc(q: torch.Tensor, r: torch.Tensor, valid: torch.Tensor, min_pixels: int = MIN_VALID_PIXELS) -> float:
    """Zero-mean NCC of q and r [h,w] over the ``valid`` [h,w] pixels; -1 below ``min_pixels``."""
    if int(valid.sum()) < min_pixels:
        return -1.0
    a = q[valid] - q[valid].mean()
    b = r[valid] - r[valid].mean()
    return float((a * b).sum() / ((a * a).sum() * (b * b).sum()).clamp_min(1e-12).sqrt())
