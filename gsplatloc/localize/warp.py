"""Warping-based pose refinement (the paper's "Base" step).

A reference view is rendered ONCE at the current pose estimate (RGB, depth, alpha). Its
pixels, back-projected with the rendered depth, are re-projected into the query image
with a candidate pose; the pose is optimised so that the query colours sampled there
(bilinear) equal the rendered colours. Pixels without a valid depth / alpha, near depth
edges or falling outside the query are masked; the best pose seen is kept.

Two solvers of the same objective:

* :func:`gsplatloc.localize.warp_gn.refine_gauss_newton` (default): robust Gauss-Newton /
  Levenberg-Marquardt on se(3), coarse to fine, with an affine brightness model.
* :func:`refine_adam`: the paper's setting -- Adam on (quaternion, translation), lr 1e-3,
  a fixed number of iterations (250 indoor, 350 outdoor), L1 photometric loss.

Poses are world-to-camera (R [3,3], t [3]) tensors; the reference pose is (R0, t0).
"""
from __future__ import annotations

import math
from typing import Optional

import torch

from ..geometry import quat_to_rotmat_torch
from .warp_config import WarpConfig, WarpResult, compose
from .warp_gn import MIN_VALID, refine_gauss_newton
from .warp_image import _Level, _pyramid, _sample

def _adam_loss(level: _Level, q: torch.Tensor, tr: torch.Tensor):
    """L1 photometric loss of the level's reference pixels warped by (quaternion q [4],
    translation tr [3]) -> (loss, rotation [3,3], valid pixels), or None when fewer
    than MIN_VALID land in the query."""
    C = level.ref.shape[1]
    Rrel = quat_to_rotmat_torch(q)
    Xq = level.X @ Rrel.T + tr
    z = Xq[:, 2]
    u = level.K[0, 0] * Xq[:, 0] / z.clamp_min(1e-6) + level.K[0, 2]
    v = level.K[1, 1] * Xq[:, 1] / z.clamp_min(1e-6) + level.K[1, 2]
    ok = (z > 1e-6) & (u >= 0) & (u <= level.width) & (v >= 0) & (v <= level.height)
    if int(ok.sum()) < MIN_VALID:
        return None
    s = _sample(level.query[:, :C], torch.stack([u, v], -1)[ok], level.width, level.height)
    return (s - level.ref[ok]).abs().mean(), Rrel, int(ok.sum())


def refine_adam(query: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor,
                K: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
                cfg: Optional[WarpConfig] = None) -> WarpResult:
    """The paper's solver: Adam on a quaternion and a translation, L1 photometric loss
    over the warped reference pixels at full resolution; the best pose seen is kept."""
    cfg = cfg or WarpConfig()
    level = _pyramid(query.float(), rgb.float(), depth.float(), alpha.float(), K.float(), 1)[-1]
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], device=query.device, requires_grad=True)
    tr = torch.zeros(3, device=query.device, requires_grad=True)
    opt = torch.optim.Adam([q, tr], lr=cfg.adam_lr)
    best, initial, history = None, math.nan, []
    for it in range(cfg.adam_iterations + 1):
        step = _adam_loss(level, q, tr)
        if step is None:
            break
        loss, Rrel, n_ok = step
        lf = float(loss.detach())
        if it == 0:
            initial = lf
        if best is None or lf < best[0]:
            best = (lf, Rrel.detach().clone(), tr.detach().clone(), n_ok)
        if it == cfg.adam_iterations:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
        if cfg.record:
            history.append(compose(Rrel.detach().double(), tr.detach().double(), R0.double(), t0.double()))
    if best is None:
        return WarpResult(R0.clone(), t0.clone(), math.nan, math.nan, 0, 0, history)
    lf, Rrel, trel, npx = best
    R, t = compose(Rrel.double(), trel.double(), R0.double(), t0.double())
    return WarpResult(R, t, lf, initial, cfg.adam_iterations, npx, history)


def refine(query, rgb, depth, alpha, K, R0, t0, cfg: Optional[WarpConfig] = None) -> WarpResult:
    """Refine (R0, t0) by the solver ``cfg.solver`` (see the module docstring)."""
    cfg = cfg or WarpConfig()
    if cfg.solver == "gn":
        return refine_gauss_newton(query, rgb, depth, alpha, K, R0, t0, cfg)
    if cfg.solver == "adam":
        return refine_adam(query, rgb, depth, alpha, K, R0, t0, cfg)
    raise ValueError(f"unknown warp solver {cfg.solver!r} (gn or adam)")
