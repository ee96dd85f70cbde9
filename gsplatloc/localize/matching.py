"""2D-3D matching by cosine similarity of XFeat descriptors.

Coarse: every query keypoint against the descriptor of every landmark (or matchable
Gaussian), argmax per keypoint, with an optional Lowe ratio test (the paper applies
none). Fine without landmarks: query keypoints against a rendered feature map.

On CPU float32 tensors the search runs in the compiled extension
(``gsplatloc.localize.kernels.nearest_top2``: one pass, no [K, N] similarity matrix,
the same matches; ``benchmarks/matching_bench.py``); the PyTorch path is the reference
and serves CUDA.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch
import torch.nn.functional as F


@dataclass
class Matches:
    """query_idx [M] (keypoint index), target_idx [M] (Gaussian or pixel index), sim [M]."""

    query_idx: torch.Tensor
    target_idx: torch.Tensor
    sim: torch.Tensor

    def __len__(self) -> int:
        return int(self.query_idx.shape[0])


Backend = Literal["auto", "cpp", "torch"]


def _use_cpp(backend: Backend, desc: torch.Tensor, targets: torch.Tensor) -> bool:
    """Whether the compiled search serves (``auto``: CPU float32 inputs and the extension
    loads; ``cpp``: required, with a clear error)."""
    from ..compiled import float32_cpu, use_compiled

    return use_compiled(backend, float32_cpu(desc, targets),
                        "matching backend='cpp' needs float32 CPU descriptors and targets")


def nearest_neighbours(desc: torch.Tensor, targets: torch.Tensor, chunk: int = 8192,
                       second: bool = False, backend: Backend = "auto"
                       ) -> tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
    """For unit descriptors [K,D] and unit targets [N,D]: best index [K], best similarity [K]
    and (with ``second``) the second-best similarity [K]. Best and second start at -2; a
    tie keeps the lower index. PyTorch: in chunks of ``chunk`` targets; see
    :func:`_use_cpp` for the compiled path."""
    if _use_cpp(backend, desc, targets):
        from .kernels import nearest_top2

        return nearest_top2(desc, targets, second)
    K = desc.shape[0]
    best = torch.full((K,), -2.0, device=desc.device, dtype=desc.dtype)
    arg = torch.zeros(K, dtype=torch.long, device=desc.device)
    sec = torch.full((K,), -2.0, device=desc.device, dtype=desc.dtype) if second else None
    for s in range(0, targets.shape[0], chunk):
        sim = desc @ targets[s : s + chunk].T  # [K, c]
        if second:
            k = min(2, sim.shape[1])
            top = sim.topk(k, dim=1)
            cand = torch.cat([best[:, None], sec[:, None], top.values], dim=1)
            two = cand.topk(2, dim=1).values
            new_best = top.values[:, 0] > best
            arg = torch.where(new_best, top.indices[:, 0] + s, arg)
            best, sec = two[:, 0], two[:, 1]
        else:
            v, i = sim.max(dim=1)
            upd = v > best
            best = torch.where(upd, v, best)
            arg = torch.where(upd, i + s, arg)
    return arg, best, sec


def match_descriptors(desc: torch.Tensor, targets: torch.Tensor, ratio: Optional[float] = None,
                      chunk: int = 8192, backend: Backend = "auto") -> Matches:
    """Match query descriptors [K,D] to targets [N,D] (both unit norm) by cosine similarity:
    each keypoint's most similar target, kept with ``ratio`` only where it passes Lowe's
    test on cosine distances ((1 - s1) < ratio (1 - s2)); ``backend`` as in
    :func:`nearest_neighbours`.
    """
    if desc.shape[0] == 0 or targets.shape[0] == 0:
        e = torch.zeros(0, dtype=torch.long, device=desc.device)
        return Matches(e, e, torch.zeros(0, device=desc.device))
    arg, best, sec = nearest_neighbours(desc, targets, chunk, second=ratio is not None, backend=backend)
    keep = best > -1.0  # any similarity: a best of -1 or less is no real match
    if ratio is not None:
        keep &= (1 - best) < ratio * (1 - sec)
    q = keep.nonzero()[:, 0]
    return Matches(q, arg[q], best[q])


def normalize_features(features: torch.Tensor) -> torch.Tensor:
    """Gaussian descriptors [N,D] -> unit vectors (zero rows stay zero)."""
    return F.normalize(features.float(), dim=-1)
