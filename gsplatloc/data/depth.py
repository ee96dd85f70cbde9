"""Initial point cloud from depth maps: back-project, voxel-downsample, keep colours.

:func:`backproject_depth` is what every reader uses when a scene has depth but no SfM
points (7-Scenes, TUM RGB-D, a canonical scene with ``depths/`` and an empty points3D).
Pixel (column u, row v) is the image point (u + 0.5, v + 0.5) (COLMAP convention), so a
pixel with depth z back-projects to x_cam = z ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1)
and to the world point R^T (x_cam - t).

Cost is bounded whatever the number of frames: at most ``max_frames`` frames (evenly
spaced) are read, the pixel stride is chosen so that at most ``max_samples`` pixels are
back-projected, and the voxel size grows until at most ``max_points`` voxels remain.
"""
from __future__ import annotations

import logging
from typing import Optional, Sequence

import numpy as np

from ..errors import SceneError
from .scene import Frame

log = logging.getLogger(__name__)


def backproject_depth(
    frames: Sequence[Frame],
    stride: Optional[int] = None,
    max_depth: Optional[float] = None,
    voxel: Optional[float] = None,
    max_points: int = 200_000,
    max_frames: int = 150,
    max_samples: int = 2_000_000,
    min_depth: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the depth of ``frames`` into a coloured, voxel-downsampled cloud.

    frames: frames with ``depth_path`` (others are skipped); their image and depth are
        loaded at ``frame.camera`` size (so a ``max_side`` scene works unchanged).
    stride: pixel stride (None: the smallest stride that keeps the number of
        back-projected pixels <= ``max_samples``).
    max_depth: ignore depths beyond this (scene units); None keeps all.
    voxel: voxel edge (scene units); None: start from the footprint of one sampled pixel
        at the median depth. In both cases it grows x1.25 until <= ``max_points`` voxels.
    Returns points [P,3] float64 (mean xyz per voxel) and colours [P,3] uint8 (mean RGB).
    """
    with_depth = [f for f in frames if f.depth_path is not None]
    if not with_depth:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    if len(with_depth) > max_frames:
        idx = np.unique(np.linspace(0, len(with_depth) - 1, max_frames).round().astype(int))
        with_depth = [with_depth[i] for i in idx]
    if stride is None:
        pixels = sum(f.camera.width * f.camera.height for f in with_depth)
        stride = max(1, int(np.ceil(np.sqrt(pixels / max_samples))))
    stride = int(stride)
    if stride < 1:
        raise SceneError(f"depth back-projection: stride must be >= 1, got {stride}")

    samples = [sm for f in with_depth if (sm := _frame_samples(f, stride, min_depth, max_depth)) is not None]
    xyz_parts = [sm[0] for sm in samples]
    rgb_parts = [sm[1] for sm in samples]
    footprints = [sm[2] for sm in samples]
    if not xyz_parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    xyz = np.concatenate(xyz_parts)
    rgb = np.concatenate(rgb_parts)
    if voxel is None:
        voxel = float(np.median(footprints))
    return voxel_downsample(xyz, rgb, voxel, max_points)


def _frame_samples(f: Frame, stride: int, min_depth: float,
                   max_depth: Optional[float]) -> Optional[tuple[np.ndarray, np.ndarray, float]]:
    """Every ``stride``-th pixel of ``f`` with a valid depth, back-projected: (world
    points [N,3] float64, colours [N,3] uint8, footprint of one sample at the median
    depth), or None when no sampled pixel has a depth in (min_depth, max_depth]."""
    depth = f.load_depth()
    cam = f.camera
    rows = np.arange(stride // 2, cam.height, stride)
    cols = np.arange(stride // 2, cam.width, stride)
    z = depth[np.ix_(rows, cols)]
    ok = np.isfinite(z) & (z > min_depth)
    if max_depth is not None:
        ok &= z <= max_depth
    if not ok.any():
        return None
    vv, uu = np.nonzero(ok)
    z = z[vv, uu].astype(np.float64)
    u = cols[uu] + 0.5
    v = rows[vv] + 0.5
    xc = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=1)
    xyz = np.einsum("nj,jk->nk", xc - f.t, f.R)  # R^T (x_cam - t) per row (einsum: BLAS is slow for [N,3]@[3,3] here)
    rgb = f.load_image()[rows[vv], cols[uu]]
    return xyz, rgb, float(np.median(z) * stride / max(cam.fx, cam.fy))


def voxel_downsample(
    xyz: np.ndarray, rgb: np.ndarray, voxel: float, max_points: int = 200_000
) -> tuple[np.ndarray, np.ndarray]:
    """Mean xyz and mean colour per occupied voxel; grows ``voxel`` until <= max_points."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.asarray(rgb).reshape(-1, 3)
    if len(xyz) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    voxel = float(voxel)
    if not np.isfinite(voxel) or voxel <= 0:
        extent = float(np.ptp(xyz, axis=0).max())
        voxel = extent / 1000.0 if extent > 0 else 1.0
    lo = xyz.min(axis=0)
    while True:
        keys = np.floor((xyz - lo) / voxel).astype(np.int64)
        dims = keys.max(axis=0) + 1
        if float(np.prod(dims.astype(np.float64))) > 4e18:  # keys would overflow int64
            voxel *= 2.0
            continue
        flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
        uniq, inverse = np.unique(flat, return_inverse=True)
        if len(uniq) <= max_points:
            break
        voxel *= max(1.25, (len(uniq) / max_points) ** 0.5 * 1.05)  # surfaces: count ~ voxel^-2
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse).astype(np.float64)[:, None]
    pts = np.stack([np.bincount(inverse, weights=xyz[:, k]) for k in range(3)], axis=1) / counts
    col = np.stack([np.bincount(inverse, weights=rgb[:, k].astype(np.float64)) for k in range(3)], axis=1) / counts
    log.debug("voxel grid %.4g: %d samples -> %d points", voxel, len(xyz), len(pts))
    return pts, np.clip(np.round(col), 0, 255).astype(np.uint8)
