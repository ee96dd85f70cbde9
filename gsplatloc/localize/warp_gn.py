"""The warp's Gauss-Newton solver: robust (Huber) Levenberg-Marquardt on se(3) with an
analytic Jacobian, coarse to fine over the image pyramid, with an affine brightness model
(log gain, bias) for auto-exposure cameras.

Poses are world-to-camera (R [3,3], t [3]) tensors; the reference pose is (R0, t0), and
the solver works on the pose relative to it (Rrel, trel, ab = (log gain, bias)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch

from ..geometry import so3_exp_torch
from .warp_config import WarpConfig, WarpResult, compose
from .warp_image import _Level, _pyramid, _sample

#: Huber threshold on colour residuals (0..1 units), see docs/benchmarks.md
HUBER = 0.07
#: Levenberg-Marquardt damping, relative to the diagonal of the normal equations
DAMPING = 1e-4
#: per-residual weight of the prior that holds gain and bias near the current estimate
BRIGHTNESS_PRIOR = 1e-3
#: fewer valid warped pixels than this: stop and keep the best pose
MIN_VALID = 200
#: pose parameters (se(3) increment v, w) plus the brightness model (log gain, bias)
N_PARAMS = 8


def _projection_jacobian(X: torch.Tensor, zi: torch.Tensor, fx, fy) -> torch.Tensor:
    """d(u, v)/d(xi) [M,2,6] of pinhole pixels of camera points X [M,3] (zi = 1/z [M])
    under a left se(3) increment X' = X + w x X + v (xi = (v, w)).

    In closed form: with du/dX = (a, 0, c), a = fx/z, c = -fx x/z^2 and dv/dX = (0, b, e),
    b = fy/z, e = -fy y/z^2, and dX/dw = -[X]x, the rows are
    (a, 0, c, c y, a z - c x, -a y) and (0, b, e, e y - b z, -e x, b x)."""
    Xx, Xy, Xz = X.unbind(-1)
    a = fx * zi
    b = fy * zi
    c = -a * Xx * zi
    e = -b * Xy * zi
    J = X.new_zeros(X.shape[0], 2, 6)
    J[:, 0, 0] = a
    J[:, 0, 2] = c
    J[:, 0, 3] = c * Xy
    J[:, 0, 4] = a * Xz - c * Xx
    J[:, 0, 5] = -a * Xy
    J[:, 1, 1] = b
    J[:, 1, 2] = e
    J[:, 1, 3] = e * Xy - b * Xz
    J[:, 1, 4] = -e * Xx
    J[:, 1, 5] = b * Xx
    return J


def _residuals(level: _Level, Rrel: torch.Tensor, trel: torch.Tensor, ab: torch.Tensor, jacobian: bool = True):
    """Warp reference points with (Rrel, trel) -> residuals [M,C], Jacobians [M,C,6+2], mask."""
    Xq = level.X @ Rrel.T + trel
    z = Xq[:, 2]
    fx, fy, cx, cy = level.K[0, 0], level.K[1, 1], level.K[0, 2], level.K[1, 2]
    zi = 1.0 / z.clamp_min(1e-6)
    u = fx * Xq[:, 0] * zi + cx
    v = fy * Xq[:, 1] * zi + cy
    ok = (z > 1e-6) & (u >= 1.0) & (u <= level.width - 1.0) & (v >= 1.0) & (v <= level.height - 1.0)
    uv = torch.stack([u, v], -1)[ok]
    C = level.ref.shape[1]
    s = _sample(level.query, uv, level.width, level.height)  # [M, 3C]
    Iq, gx, gy = s[:, :C], s[:, C:2 * C], s[:, 2 * C:]
    gain = torch.exp(ab[0])
    scaled = gain * level.ref[ok]
    pred = scaled + ab[1]
    r = Iq - pred  # [M,C]
    if not jacobian:
        return r, None, ok
    duv = _projection_jacobian(Xq[ok], zi[ok], fx, fy)  # [M,2,6]
    J = gx[:, :, None] * duv[:, None, 0, :] + gy[:, :, None] * duv[:, None, 1, :]  # [M,C,6]
    Jab = torch.stack([-scaled, -torch.ones_like(pred)], -1)  # d r / d(log gain, bias): -gain ref, -1
    return r, torch.cat([J, Jab], -1), ok


def _huber_weights(r: torch.Tensor, k: float) -> torch.Tensor:
    """IRLS weights of the Huber loss for residuals r (any shape): 1 inside k, k / |r| out."""
    a = r.abs()
    return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


def _huber(a: torch.Tensor, k: float) -> torch.Tensor:
    """Huber loss of absolute residuals a."""
    return torch.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))


@dataclass
class _Terms:
    """One level's photometric objective at a pose: the Huber sum over the valid
    residuals, the valid pixels and, when asked for, the sums of the normal equations
    H = sum w J J^T [n,n] and g = sum w J r [n] (Huber weights w; not yet divided by the
    residual count)."""

    huber_sum: float
    n_ok: int
    H: Optional[torch.Tensor] = None
    g: Optional[torch.Tensor] = None


def _terms_torch(level: _Level, pose, k: float, n_par: int, jacobian: bool) -> _Terms:
    """:class:`_Terms` from :func:`_residuals` (the reference of the compiled kernel)."""
    r, J, ok = _residuals(level, *pose, jacobian=jacobian)
    terms = _Terms(float(_huber(r.abs(), k).sum()), int(ok.sum()))
    if jacobian:
        w = _huber_weights(r, k)
        Jm = J[..., :n_par].reshape(-1, n_par)
        JtW = (Jm * w.reshape(-1)[:, None]).T
        terms.H, terms.g = JtW @ Jm, JtW @ r.reshape(-1)
    return terms


def _terms_cpp(level: _Level, pose, k: float, n_par: int, jacobian: bool) -> _Terms:
    """:class:`_Terms` from the compiled kernel (float64 CPU)."""
    from .kernels import warp_terms

    Rr, tr, ab = pose
    H, g, huber_sum, n_ok = warp_terms(level.X, level.ref, level.query_hwc, level.K, Rr, tr, ab, k, n_par, jacobian)
    return _Terms(huber_sum, n_ok, H if jacobian else None, g if jacobian else None)


def _use_cpp(cfg: WarpConfig, device: torch.device, dtype: torch.dtype) -> bool:
    """Whether levels on ``device`` in ``dtype`` are evaluated by the compiled kernel."""
    from ..compiled import use_compiled

    return use_compiled(cfg.backend, device.type == "cpu" and dtype == torch.float64,
                        "WarpConfig.backend='cpp' needs CPU tensors (the warp runs in float64 there)")


def _penalized(terms: _Terms, num_pixels: int, channels: int, k: float) -> float:
    """Robust mean over ALL of a level's pixels, a pixel warped out of the query counting
    as a residual of 2k (Huber 1.5 k^2 per channel), so that poses are compared on the
    same pixel set."""
    n_out = (num_pixels - terms.n_ok) * channels
    return float((terms.huber_sum + n_out * 1.5 * k * k) / max(num_pixels * channels, 1))


class _GNProblem:
    """The robust photometric alignment objective on every pyramid level
    (:func:`_penalized`: Huber, out-of-image pixels penalised) and its LM steps."""

    def __init__(self, levels: list[_Level], cfg: WarpConfig):
        self.levels, self.cfg, self.k = levels, cfg, HUBER
        X = levels[-1].X
        self._terms = _terms_cpp if _use_cpp(cfg, X.device, X.dtype) else _terms_torch

    def terms(self, li: int, pose, jacobian: bool = True) -> _Terms:
        """The photometric :class:`_Terms` of level ``li`` at ``pose`` = (Rrel, trel, ab)."""
        return self._terms(self.levels[li], pose, self.k, N_PARAMS, jacobian)

    def loss(self, li: int, pose, terms: Optional[_Terms] = None) -> float:
        """Objective on level ``li`` at the relative pose (its terms reused when given)."""
        if terms is None:
            terms = self.terms(li, pose, jacobian=False)
        level = self.levels[li]
        return _penalized(terms, level.X.shape[0], level.ref.shape[1], self.k)

    def score(self, pose) -> tuple[float, int]:
        """(objective, valid pixels) at the finest level: how poses are compared."""
        li = len(self.levels) - 1
        terms = self.terms(li, pose, jacobian=False)
        return self.loss(li, pose, terms), terms.n_ok

    def step(self, li: int, terms: _Terms, lam: float) -> Optional[torch.Tensor]:
        """LM increment [N_PARAMS] from the normal equations of the mean robust loss
        (``terms`` with the Jacobian sums); None if singular."""
        npix = max(self.levels[li].X.shape[0] * self.levels[li].ref.shape[1], 1)
        H = terms.H / npix
        g = terms.g / npix
        H = H + lam * torch.diag(H.diagonal().clamp_min(1e-12))
        H[6:, 6:] += torch.eye(2, dtype=H.dtype, device=H.device) * BRIGHTNESS_PRIOR
        try:
            return -torch.linalg.solve(H, g)
        except RuntimeError:
            return None


def _apply(pose, delta: torch.Tensor):
    """Left-multiply the pose by exp(delta[:6]); delta[6:8] updates (log gain, bias)."""
    Rc, tc, abc = pose
    dR = so3_exp_torch(delta[3:6])
    return dR @ Rc, dR @ tc + delta[:3], abc + delta[6:8]


def _lm_level(prob: _GNProblem, li: int, pose, iterations: int, best: list, record):
    """Levenberg-Marquardt on level ``li`` from ``pose`` = (Rrel, trel, ab).

    A step is accepted only if it lowers the level's objective (else the damping grows
    tenfold and the step is retried). On the finest level every accepted pose is scored
    and ``best`` = [score, pose, pixels] updated. Returns (last accepted pose, steps)."""
    is_finest = li == len(prob.levels) - 1
    lam, steps, state = DAMPING, 0, None
    for _ in range(iterations):
        if state is None:
            terms = prob.terms(li, pose)
            if terms.n_ok < MIN_VALID:
                break
            state = (terms, prob.loss(li, pose, terms))
        terms, loss_c = state
        delta = prob.step(li, terms, lam)
        if delta is None:
            break
        cand = _apply(pose, delta)
        tn = prob.terms(li, cand)
        steps += 1
        loss_n = prob.loss(li, cand, tn) if tn.n_ok >= MIN_VALID else math.inf
        if loss_n > loss_c:
            lam *= 10  # rejected step: damp more and retry from the accepted iterate
            if lam > 1e4:
                break
            continue
        lam = max(lam / 3, 1e-8)
        pose, state = cand, (tn, loss_n)
        if record is not None:
            record(pose)
        if is_finest:  # loss_n is the finest level's score (what prob.score computes)
            _keep_best(best, pose, loss_n, tn.n_ok)
        if float(delta[:6].abs().max()) < 1e-7:
            break
    return pose, steps


def _keep_best(best: list, pose, score: float, n_ok: int) -> None:
    """best = [score, pose, valid pixels] of the lowest finest-level score seen."""
    if score < best[0]:
        best[:] = [score, pose, n_ok]


def _level_iterations(cfg: WarpConfig, num_levels: int) -> list[int]:
    """``cfg.iterations`` matched to the pyramid actually built (coarse to fine)."""
    its = list(cfg.iterations)
    if len(its) < num_levels:
        return [its[0]] * (num_levels - len(its)) + its
    return its[-num_levels:]


def _levels(query: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, K: torch.Tensor,
            num_levels: int, dtype: torch.dtype) -> list[_Level]:
    """The pyramid with every level's points, colours, query and K in ``dtype``."""
    levels = _pyramid(query.float(), rgb.float(), depth.float(), alpha.float(), K.float(), num_levels, dtype)
    for level in levels:
        level.X, level.ref, level.query, level.K = (x.to(dtype) for x in (level.X, level.ref, level.query, level.K))
    return levels


def refine_gauss_newton(query: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor,
                        K: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
                        cfg: Optional[WarpConfig] = None) -> WarpResult:
    """Robust GN/LM alignment of the query [H,W,C] to a reference render at (R0, t0).

    rgb [H,W,C], depth [H,W], alpha [H,W] are the render at (R0, t0) with K [3,3] (the
    query's intrinsics, same size). Levels run coarse to fine; after every level and
    every finest-level step the pose is scored at full resolution on a fixed pixel set,
    and the best pose seen (the start included) is returned.
    """
    cfg = cfg or WarpConfig()
    dev = query.device
    dtype = torch.float64 if dev.type == "cpu" else torch.float32
    levels = _levels(query, rgb, depth, alpha, K, cfg.levels, dtype)
    if levels[-1].X.shape[0] < MIN_VALID:
        return WarpResult(R0.clone(), t0.clone(), math.nan, math.nan, 0, int(levels[-1].X.shape[0]), [])
    prob = _GNProblem(levels, cfg)
    pose = (torch.eye(3, dtype=dtype, device=dev), torch.zeros(3, dtype=dtype, device=dev),
            torch.zeros(2, dtype=dtype, device=dev))
    init_score, n_ok = prob.score(pose)
    best = [init_score, pose, n_ok]
    history: list = []
    record = (lambda p: history.append(compose(p[0], p[1], R0, t0))) if cfg.record else None
    total = 0
    for li, its in enumerate(_level_iterations(cfg, len(levels))):
        pose, steps = _lm_level(prob, li, pose, its, best, record)
        total += steps
        if li < len(levels) - 1:
            _keep_best(best, pose, *prob.score(pose))
    loss_f, (Rrel, trel, _), npx = best
    R, t = compose(Rrel, trel, R0, t0)
    return WarpResult(R, t, loss_f, init_score, total, npx, history)
