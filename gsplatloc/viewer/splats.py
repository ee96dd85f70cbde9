"""The map as viewer splats: a level-of-detail subset, covariances, colours and a PCA
colouring of the descriptors. Plain numpy (no viser import)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

#: default splat budget: a few hundred thousand stay interactive in a browser
DEFAULT_MAX_SPLATS = 300_000
#: Gaussians less opaque than this are never sent (invisible, only cost)
MIN_OPACITY = 0.005
#: default size limit: Gaussians whose largest axis is above this percentile are hidden
#: (the few large background splats that otherwise cover the view)
DEFAULT_MAX_SPLAT_SIZE = 98.0
# viser stores covariances as float16: keep them inside its range
_MIN_SCALE, _MAX_SCALE = 3e-4, 200.0


@dataclass
class SplatArrays:
    """What the viewer sends: ``index`` [M] into the map, ``centers`` [M,3],
    ``covariances`` [M,3,3], ``rgbs`` [M,3] and ``feature_rgbs`` [M,3] in [0,1],
    ``opacities`` [M,1], ``max_scales`` [M] (largest axis, scene units);
    ``num_total`` Gaussians in the map."""

    index: np.ndarray
    centers: np.ndarray
    covariances: np.ndarray
    rgbs: np.ndarray
    feature_rgbs: np.ndarray
    opacities: np.ndarray
    max_scales: np.ndarray
    num_total: int

    def __len__(self) -> int:
        return int(len(self.index))


def select_splats(opacities: np.ndarray, log_scales: np.ndarray, max_splats: int,
                  min_opacity: float = MIN_OPACITY) -> np.ndarray:
    """Sorted indices of at most ``max_splats`` Gaussians: those with opacity >=
    ``min_opacity``, the most visible first (opacity x the area of the two largest axes)."""
    opacities = np.asarray(opacities, dtype=np.float64).reshape(-1)
    ls = np.sort(np.asarray(log_scales, dtype=np.float64).reshape(-1, 3), axis=1)
    idx = np.flatnonzero(opacities >= min_opacity)
    if max_splats is not None and len(idx) > max_splats:
        score = np.log(np.maximum(opacities[idx], 1e-12)) + ls[idx, 1] + ls[idx, 2]
        keep = np.argpartition(-score, max_splats - 1)[:max_splats]
        idx = np.sort(idx[keep])
    return idx


def size_mask(max_scales: np.ndarray, percentile: float) -> np.ndarray:
    """Bool [M]: the Gaussians whose largest axis ``max_scales`` [M] is at most the
    ``percentile`` (0..100) of them; all at 100."""
    s = np.asarray(max_scales)
    if percentile >= 100.0 or len(s) == 0:
        return np.ones(len(s), dtype=bool)
    return s <= np.percentile(s, max(float(percentile), 0.0))


def cut_mask(heights: np.ndarray, cut: float) -> np.ndarray:
    """Bool [M]: the Gaussians whose ``heights`` [M] (along the up direction) are at most
    fraction ``cut`` of the way from their 0.5th to their 99.5th percentile; all at 1."""
    h = np.asarray(heights)
    if cut >= 1.0 or len(h) == 0:
        return np.ones(len(h), dtype=bool)
    lo, hi = float(np.percentile(h, 0.5)), float(np.percentile(h, 99.5))
    return h <= lo + cut * (hi - lo)


def covariances(quats: np.ndarray, log_scales: np.ndarray) -> np.ndarray:
    """World covariances R diag(s^2) R^T [N,3,3] from (w,x,y,z) quaternions and log-scales."""
    q = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q.T
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)
    s = np.clip(np.exp(np.asarray(log_scales, dtype=np.float64).reshape(-1, 3)), _MIN_SCALE, _MAX_SCALE)
    RS = R * s[:, None, :]
    return (RS @ RS.transpose(0, 2, 1)).astype(np.float32)


def feature_pca_rgb(features: np.ndarray, sample: int = 50_000, seed: int = 0) -> np.ndarray:
    """Descriptors [N,D] -> colours [N,3] in [0,1]: the first three principal components
    of the L2-normalised descriptors (fitted on at most ``sample`` of them), each mapped
    from its 1st..99th percentile to 0..1."""
    f = np.asarray(features, dtype=np.float32)
    n = len(f)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-8)
    rng = np.random.default_rng(seed)
    fit = f[rng.choice(n, sample, replace=False)] if n > sample else f
    mean = fit.mean(axis=0)
    _, _, vt = np.linalg.svd(fit - mean, full_matrices=False)
    comps = vt[:3]
    if len(comps) < 3:  # fewer than 3 dimensions / samples: pad with zeros
        comps = np.concatenate([comps, np.zeros((3 - len(comps), f.shape[1]), comps.dtype)])
    proj = (f - mean) @ comps.T
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    return np.clip((proj - lo) / np.maximum(hi - lo, 1e-8), 0.0, 1.0).astype(np.float32)


def splat_arrays(gmap, max_splats: Optional[int] = DEFAULT_MAX_SPLATS,
                 min_opacity: float = MIN_OPACITY) -> SplatArrays:
    """The viewer's splats of a :class:`~gsplatloc.mapping.GaussianMap`
    (DC colour: view-independent)."""
    op = gmap.opacities.detach().float().cpu().numpy()
    ls = gmap.log_scales.detach().float().cpu().numpy()
    idx = select_splats(op, ls, max_splats, min_opacity)
    if len(idx) == 0:  # nothing opaque enough: show the most opaque one rather than nothing
        idx = np.array([int(np.argmax(op))])
    quats = gmap.quats.detach().float().cpu().numpy()[idx]
    return SplatArrays(
        index=idx,
        centers=gmap.means.detach().float().cpu().numpy()[idx].astype(np.float32),
        covariances=covariances(quats, ls[idx]),
        rgbs=gmap.rgb.detach().float().cpu().numpy()[idx].astype(np.float32),
        feature_rgbs=feature_pca_rgb(gmap.features.detach().float().cpu().numpy()[idx]),
        opacities=op[idx, None].astype(np.float32),
        max_scales=np.exp(ls[idx].max(axis=1)).astype(np.float32),
        num_total=len(gmap),
    )
