"""Pose-guided matching of query keypoints to the map's landmarks (Fine's render-and-match).

At a pose estimate, the landmarks that are in front of the camera, inside the image and
not hidden behind the map's rendered surface are projected into the query; each query
keypoint is compared only with the landmarks that project within a radius of it. A
keypoint that the global (all-landmark) match of Coarse lost to a similar descriptor
elsewhere in the scene finds its landmark here, and repeated texture far away cannot
pull it off, so the matches are both more numerous and cleaner than Coarse's.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch


def project_points(xyz: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                   depth: Optional[np.ndarray] = None, depth_K: Optional[np.ndarray] = None,
                   occlusion_tolerance: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """World points xyz [N,3] seen by camera (R [3,3], t [3], K [3,3], width x height).

    Returns the indices [M] of the points in front of the camera and inside the image
    and their pixel coordinates [M,2]. With a rendered ``depth`` [h,w] (0 = empty) at
    intrinsics ``depth_K``, points more than ``occlusion_tolerance`` (relative) behind the
    rendered surface are dropped as hidden.
    """
    Xc = xyz @ R.T + t
    z = Xc[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    u = K[0, 0] * Xc[:, 0] / zs + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
    ok = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    if depth is not None:
        h, w = depth.shape
        Kd = depth_K if depth_K is not None else K
        ud = np.clip((Kd[0, 0] * Xc[:, 0] / zs + Kd[0, 2]).astype(np.int64), 0, w - 1)
        vd = np.clip((Kd[1, 1] * Xc[:, 1] / zs + Kd[1, 2]).astype(np.int64), 0, h - 1)
        d = depth[vd, ud]
        ok &= (d <= 0) | (z <= d * (1.0 + occlusion_tolerance))
    idx = np.nonzero(ok)[0]
    return idx, np.stack([u[idx], v[idx]], -1)


def guided_matches(kp_uv: np.ndarray, kp_desc: torch.Tensor, pt_uv: np.ndarray, pt_desc: torch.Tensor,
                   radius: float, max_candidates: int = 16, min_similarity: float = 0.5,
                   ratio: Optional[float] = None, backend: str = "auto") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match keypoints (pixels [K,2], unit descriptors [K,D]) to projected points (pixels
    [M,2], unit descriptors [M,D]) lying within ``radius`` px (at most ``max_candidates``
    nearest per keypoint).

    A keypoint takes its most similar candidate when the cosine similarity is at least
    ``min_similarity`` and, with ``ratio``, passes Lowe's test on cosine distances against
    the second most similar candidate ((1 - s1) < ratio (1 - s2)); a point claimed by
    several keypoints keeps only the most similar one (one-to-one). Returns keypoint
    indices [Q], point indices [Q] and similarities [Q].

    ``backend``: "python" (a cKDTree query and batched dots, the reference), "cpp" (the
    compiled extension: a grid of the points, rings of cells around each keypoint, see
    ``benchmarks/matching_bench.py``) or "auto" (cpp for float32 CPU descriptors where it
    loads).
    """
    empty = np.zeros(0, np.int64)
    if len(kp_uv) == 0 or len(pt_uv) == 0:
        return empty, empty, np.zeros(0)
    if _use_cpp(backend, kp_desc, pt_desc):
        from .kernels import guided_best

        return _select(*guided_best(kp_uv, kp_desc, pt_uv, pt_desc, radius, max_candidates), min_similarity, ratio)
    from scipy.spatial import cKDTree

    k = int(min(max_candidates, len(pt_uv)))
    dist, nn = cKDTree(pt_uv).query(kp_uv, k=k, distance_upper_bound=radius)
    dist, nn = dist.reshape(len(kp_uv), k), nn.reshape(len(kp_uv), k)
    valid = np.isfinite(dist)
    nn_safe = np.where(valid, nn, 0)
    cand = pt_desc[torch.from_numpy(nn_safe.reshape(-1))].reshape(len(kp_uv), k, -1).float()
    sim = (cand * kp_desc.float()[:, None, :]).sum(-1).cpu().numpy()
    sim = np.where(valid, sim, -2.0)
    order = np.argsort(-sim, axis=1)
    rows = np.arange(len(kp_uv))
    s1 = sim[rows, order[:, 0]]
    j1 = np.where(valid[rows, order[:, 0]], nn_safe[rows, order[:, 0]], -1)
    s2 = sim[rows, order[:, 1]] if k >= 2 else np.full(len(kp_uv), -2.0)
    return _select(j1, s1, s2, min_similarity, ratio)


def _select(j1: np.ndarray, s1: np.ndarray, s2: np.ndarray, min_similarity: float,
            ratio: Optional[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per keypoint its best point j1 [K] (-1 = none), similarity s1 [K] and second-best
    similarity s2 [K] (-2 = none) -> the matches kept by the similarity floor, the ratio
    test and the one-to-one rule: (keypoints [Q], points [Q], similarities [Q])."""
    keep = (j1 >= 0) & (s1 >= min_similarity)
    if ratio is not None:
        keep &= (s2 <= -2.0) | ((1.0 - s1) < ratio * (1.0 - s2))
    q = np.nonzero(keep)[0]
    return _one_to_one(q, j1[q], s1[q])


def _use_cpp(backend: str, kp_desc: torch.Tensor, pt_desc: torch.Tensor) -> bool:
    from ..compiled import float32_cpu, use_compiled

    return use_compiled(backend, float32_cpu(kp_desc, pt_desc),
                        "guided matching backend='cpp' needs float32 CPU descriptors", "python")


def _one_to_one(q: np.ndarray, j: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints q [Q] matched to points j [Q] with similarities s [Q]: where a point is
    claimed several times the most similar keypoint keeps it (the first on a tie)."""
    best_first = np.lexsort((-s, j))
    first = np.ones(len(q), bool)
    first[1:] = j[best_first][1:] != j[best_first][:-1]
    sel = best_first[first]
    return q[sel], j[sel], s[sel]

