"""The viewer's pictures: thumbnails, the panel's query image, the map's render at an
estimate and the difference of the two."""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np
import torch

from ..errors import GsplatlocError
from ..geometry import resize_intrinsics, viewmat

# grey level of an empty picture
BLANK = 235


def fit(img: np.ndarray, side: int) -> np.ndarray:
    """``img`` [H,W,C] resized so that its longer side is ``side`` (INTER_AREA to shrink)."""
    h, w = img.shape[:2]
    s = side / max(h, w)
    if abs(s - 1) < 1e-6:
        return img
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)


def blank(side: int) -> np.ndarray:
    """An empty 4:3 picture [3/4 side, side, 3] (uint8)."""
    return np.full((3 * side // 4, side, 3), BLANK, np.uint8)


def thumbnail(frame_or_image, side: int) -> Optional[np.ndarray]:
    """A frame's image (or an RGB image) fitted to ``side``; None if it cannot be read."""
    try:
        img = frame_or_image.load_image() if hasattr(frame_or_image, "load_image") else frame_or_image
    except GsplatlocError:
        return None  # an unreadable image: a frustum without a picture
    return None if img is None else fit(np.asarray(img)[..., :3], side)


def render_at(gmap, R: np.ndarray, t: np.ndarray, K: np.ndarray, size: tuple[int, int],
              out_size: tuple[int, int]) -> np.ndarray:
    """The map's RGB render (uint8 [h,w,3]) from world-to-camera ``R``, ``t`` with
    intrinsics ``K`` of a ``size`` (w, h) image, at ``out_size`` (w, h)."""
    K = resize_intrinsics(K, size[0], size[1], out_size[0], out_size[1])
    with torch.no_grad():
        out = gmap.render(torch.as_tensor(viewmat(R, t), dtype=torch.float32),
                          torch.as_tensor(K, dtype=torch.float32), out_size[0], out_size[1])
    return (out.rgb.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)


def difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| averaged over channels, x2, as an inferno colour map (black: equal)."""
    from matplotlib import colormaps

    d = np.abs(a.astype(np.float32) - b.astype(np.float32)).mean(axis=2) / 255.0
    return (colormaps["inferno"](np.clip(2 * d, 0, 1))[..., :3] * 255).astype(np.uint8)
