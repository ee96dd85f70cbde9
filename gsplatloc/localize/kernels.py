"""Compiled kernels of the localizer (``localize/csrc``): the photometric warp's
per-level sums and the two descriptor searches. Each has a PyTorch reference path in its
caller, chosen by :func:`gsplatloc.compiled.use_compiled`."""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from ..compiled import extension


def warp_terms(X: Tensor, ref: Tensor, query: Tensor, K: Tensor, R: Tensor, t: Tensor, ab: Tensor,
               huber: float, n_par: int, jacobian: bool) -> tuple[Tensor, Tensor, float, int]:
    """One pyramid level of the photometric warp at the relative pose (R, t), compiled:
    (H [n_par,n_par], g [n_par], Huber sum, valid pixels), the sums over the valid
    pixels and channels of w J J^T, w J r and the Huber loss (the reference is the warp's
    PyTorch path). Inputs float64 CPU: points X [P,3] in the reference camera, their
    colours ref [P,C], the query's colours and gradients query [H,W,3C] (channels last),
    K [3,3], R [3,3], t [3], (log gain, bias) ab [2]; H and g are zeros without ``jacobian``."""
    H, g, stats = extension().warp_terms(X, ref, query, K, R, t, ab, float(huber), int(n_par), bool(jacobian))
    return H, g, float(stats[0]), int(stats[1])


def nearest_top2(desc: Tensor, targets: Tensor, second: bool) -> tuple[Tensor, Tensor, Optional[Tensor]]:
    """For descriptors [K,D] and targets [N,D] (float32 CPU): the most similar target [K]
    (int64), its dot product [K] and, with ``second``, the second largest dot product [K]
    (-2 with one target), without the [K,N] matrix (the reference is
    :func:`gsplatloc.localize.matching.nearest_neighbours`'s PyTorch path)."""
    arg, best, sec = extension().nearest_top2(desc, targets, bool(second))
    return arg, best, sec if second else None


def guided_best(kp_uv, kp_desc: Tensor, pt_uv, pt_desc: Tensor, radius: float, max_candidates: int):
    """Fine's guided matching: for keypoints (pixels kp_uv [K,2], descriptors [K,D]
    float32) and projected points (pt_uv [M,2], [M,D]), among the at most
    ``max_candidates`` points nearest to each keypoint closer than ``radius`` px, the most
    similar: numpy (index [K] int64, -1 = none; similarity [K]; second-best similarity
    [K], -2 = none) (the reference is :func:`gsplatloc.localize.guided.guided_matches`)."""
    kp = torch.as_tensor(kp_uv, dtype=torch.float64)
    pt = torch.as_tensor(pt_uv, dtype=torch.float64)
    j, s1, s2 = extension().guided_best(kp, kp_desc, pt, pt_desc, float(radius), int(max_candidates))
    return j.numpy(), s1.numpy(), s2.numpy()
