"""Warping-based pose refinement (the paper's "Base" step).

A reference view is rendered ONCE at the current pose estimate (RGB, depth, alpha). Its
pixels, back-projected with the rendered depth, are re-projected into the query image
with a candidate pose; the pose is optimised so that the query colours sampled there
(bilinear) equal the rendered colours. Pixels without a valid depth / alpha, near depth
edges or falling outside the query are masked; the best pose seen is kept.

Two solvers of the same objective:

* :func:`refine_gauss_newton` (default): robust (Huber) Gauss-Newton / Levenberg-Marquardt
  on se(3) with an analytic Jacobian, coarse-to-fine over an image pyramid, with an
  optional affine brightness model (gain, bias) for auto-exposure cameras.
* :func:`refine_adam`: the paper's setting -- Adam on (quaternion, translation), lr 1e-3,
  a fixed number of iterations (250 indoor, 350 outdoor), L1 photometric loss.

Poses are world-to-camera (R [3,3], t [3]) tensors; the reference pose is (R0, t0).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import quat_to_rotmat_torch, so3_exp_torch
from ..util.config import ConfigError, check_config
from ..util.constants import REFERENCE_SIDE_PX


@dataclass
class WarpConfig:
    solver: Literal["gn", "adam"] = "gn"  # robust Gauss-Newton/LM, or the paper's Adam
    levels: int = 4  # pyramid levels (GN), finest = full resolution
    iterations: tuple = (15, 12, 10, 8)  # GN iterations per level, coarse to fine
    max_pixels: int = 30_000  # reference pixels used per level (strongest gradients first)
    min_alpha: float = 0.95
    max_depth_edge: float = 0.02  # relative depth jump to a 4-neighbour that masks a pixel
    # Huber threshold on colour residuals (0..1 units). 0.07 since the 640 px maps (was 0.05):
    # Base median cm ngp_fox 0.181 -> 0.145, strecha 1.285 -> 1.272, tum 1.736 -> 1.688 (a
    # second tum build 1.661 -> 1.185), generated room 0.549 -> 0.476; 0.1 and 0.15 help tum
    # more but cost the room (0.728, 1.381) and strecha (0.15: 2.17)
    huber: float = 0.07
    affine_brightness: bool = True
    damping: float = 1e-4  # LM damping (relative to the diagonal)
    brightness_prior: float = 1e-3  # per-residual weight of the prior holding gain/bias
    min_valid: int = 200  # fewer valid warped pixels than this: stop, keep the best pose
    # Fine's 2D-3D inlier matches as an extra robust reprojection term (Fine variant only):
    # weight relative to the mean photometric term, keypoint noise in px at 640 px width
    geo_weight: float = 0.01
    geo_sigma_px: float = 2.0
    geo_huber: float = 2.0  # in sigmas
    # who evaluates a level's objective and normal equations: "cpp" = the compiled kernel
    # (gsplatloc/localize/csrc/warp_cpu.cpp; float64 CPU tensors), "torch" = the PyTorch
    # reference (_terms_torch), "auto" = cpp on CPU where the compiled backend loads.
    # Same sums to float rounding; the kernel skips the per-pixel residual and Jacobian
    # tensors: the warp of a 640 px query 0.67-0.77 -> 0.19-0.27 s (ngp_fox, 2 AVX2 cores)
    backend: Literal["auto", "torch", "cpp"] = "auto"
    adam_iterations: int = 250
    adam_lr: float = 1e-3
    record: bool = False  # keep the pose after every iteration (figures)

    def __post_init__(self) -> None:
        check_config(self, integers=("levels", "max_pixels", "min_valid", "adam_iterations"),
                     positive=("levels", "max_pixels", "huber", "damping", "min_valid", "geo_sigma_px",
                               "geo_huber", "adam_lr", "max_depth_edge"),
                     nonnegative=("brightness_prior", "geo_weight", "adam_iterations"), unit=("min_alpha",))
        if self.backend not in ("auto", "torch", "cpp"):
            raise ConfigError(f"WarpConfig.backend = {self.backend!r}: expected auto, torch or cpp")
        its = tuple(self.iterations)
        if not its or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in its):
            raise ConfigError(f"WarpConfig.iterations = {self.iterations!r}: expected non-negative integers per level")


@dataclass
class WarpResult:
    R: torch.Tensor  # [3,3]
    t: torch.Tensor  # [3]
    loss: float  # final robust mean residual at the finest level (best pose)
    initial_loss: float
    iterations: int
    num_pixels: int
    history: list = field(default_factory=list)  # [(R, t)] per iteration when recorded
    photometric: float = math.nan  # photometric term alone at the returned pose (== loss without geo)


# ---------------------------------------------------------------------- image helpers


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
    if score.device.type == "cpu":  # a partition, O(N): 1 ms against topk's 7 for 30k of 300k
        part = np.argpartition(-score.numpy(), k - 1)[:k]
        return torch.from_numpy(np.sort(part))
    return score.topk(k, sorted=False).indices.sort().values


def _select_pixels(rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, K: torch.Tensor,
                   cfg: WarpConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference pixels worth warping -> (points [P,3] in the reference camera, colours [P,C])."""
    _, C, H, W = rgb.shape
    d = depth[0, 0]
    valid = (d > 0) & (alpha[0, 0] >= cfg.min_alpha)
    # depth edges: a relative jump to any 4-neighbour
    dp = F.pad(d[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    jump = torch.maximum(torch.maximum((dp[1:-1, 2:] - d).abs(), (dp[1:-1, :-2] - d).abs()),
                         torch.maximum((dp[2:, 1:-1] - d).abs(), (dp[:-2, 1:-1] - d).abs()))
    valid &= jump < cfg.max_depth_edge * d.clamp_min(1e-6)
    valid[0, :] = valid[-1, :] = False
    valid[:, 0] = valid[:, -1] = False
    idx = valid.reshape(-1).nonzero()[:, 0]
    if idx.numel() > cfg.max_pixels:
        # the strongest gradients (|d/dx| + |d/dy| summed over channels), kept in raster order
        g = _gradients(rgb)[0].abs().sum(0)  # [H,W]
        idx = idx[_top_indices(g.reshape(-1)[idx], cfg.max_pixels)]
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
             cfg: WarpConfig, levels: int, dtype: Optional[torch.dtype] = None) -> list[_Level]:
    """Coarse-to-fine levels; the query's colours and gradients are built in ``dtype``
    (default: the query's), channels last, and each level's ``query`` is a [1,3C,H,W]
    view of them (``query_hwc`` then costs no copy)."""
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
        if lvl > 0 and min(H, W) < 32:  # too coarse to carry structure
            break
        X, ref = _select_pixels(r, dep, al, Kl, cfg)
        out.append(_Level(Kl, W, H, _with_gradients_hwc(q).permute(2, 0, 1)[None], X, ref))
    return out[::-1]  # coarse to fine


# ---------------------------------------------------------------------- Gauss-Newton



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
    from ..render.cpp_backend import warp_terms

    Rr, tr, ab = pose
    H, g, huber_sum, n_ok = warp_terms(level.X, level.ref, level.query_hwc, level.K, Rr, tr, ab, k, n_par, jacobian)
    return _Terms(huber_sum, n_ok, H if jacobian else None, g if jacobian else None)


def _use_cpp(cfg: WarpConfig, device: torch.device, dtype: torch.dtype) -> bool:
    """Whether levels on ``device`` in ``dtype`` are evaluated by the compiled kernel."""
    from ..render.cpp_backend import use_compiled

    return use_compiled(cfg.backend, device.type == "cpu" and dtype == torch.float64,
                        "WarpConfig.backend='cpp' needs CPU tensors (the warp runs in float64 there)")


def _penalized(terms: _Terms, num_pixels: int, channels: int, k: float) -> float:
    """Robust mean over ALL of a level's pixels, a pixel warped out of the query counting
    as a residual of 2k (Huber 1.5 k^2 per channel), so that poses are compared on the
    same pixel set."""
    n_out = (num_pixels - terms.n_ok) * channels
    return float((terms.huber_sum + n_out * 1.5 * k * k) / max(num_pixels * channels, 1))


@dataclass
class _Geo:
    """2D-3D matches for the reprojection term at one level: points in the reference
    camera frame [M,3], their query pixels at this level [M,2], noise sigma (px)."""

    X: torch.Tensor
    uv: torch.Tensor
    sigma: float


def _geo_residuals(geo: _Geo, K: torch.Tensor, Rrel: torch.Tensor, trel: torch.Tensor, jacobian: bool = True):
    """Reprojection residuals [M,2] in sigmas and their Jacobians [M,2,6]."""
    X = geo.X @ Rrel.T + trel
    z = X[:, 2].clamp_min(1e-6)
    zi = 1.0 / z
    fx, fy = K[0, 0], K[1, 1]
    u = fx * X[:, 0] * zi + K[0, 2]
    v = fy * X[:, 1] * zi + K[1, 2]
    r = (torch.stack([u, v], -1) - geo.uv) / geo.sigma
    if not jacobian:
        return r, None
    return r, _projection_jacobian(X, zi, fx, fy) / geo.sigma


def _geo_loss(r: torch.Tensor, k: float) -> float:
    return float(_huber(r.abs(), k).mean())


class _GNProblem:
    """The robust alignment objective on every pyramid level: the photometric term
    (:func:`_penalized`: Huber, out-of-image pixels penalised) plus, when Fine's matches
    are given, ``lam_g`` x the robust reprojection term."""

    def __init__(self, levels: list[_Level], cfg: WarpConfig, geo, R0: torch.Tensor, t0: torch.Tensor,
                 query_width: int):
        self.levels, self.cfg, self.k = levels, cfg, cfg.huber
        self.n_par = 8 if cfg.affine_brightness else 6
        X = levels[-1].X
        self._terms = _terms_cpp if _use_cpp(cfg, X.device, X.dtype) else _terms_torch
        self.geos: list = [None] * len(levels)
        self.lam_g = 0.0
        if geo is not None and len(geo[0]) >= 6:
            Xw = torch.as_tensor(geo[0], dtype=X.dtype, device=X.device)
            Xr = Xw @ R0.to(X.dtype).T + t0.to(X.dtype)
            uv0 = torch.as_tensor(geo[1], dtype=X.dtype, device=X.device)
            for i, level in enumerate(levels):
                self.geos[i] = _Geo(Xr, uv0 * (level.width / query_width),
                                    cfg.geo_sigma_px * level.width / REFERENCE_SIDE_PX)
            self.lam_g = cfg.geo_weight

    def terms(self, li: int, pose, jacobian: bool = True) -> _Terms:
        """The photometric :class:`_Terms` of level ``li`` at ``pose`` = (Rrel, trel, ab)."""
        return self._terms(self.levels[li], pose, self.k, self.n_par, jacobian)

    def photometric(self, li: int, terms: _Terms) -> float:
        """The photometric term alone (:func:`_penalized`) from level ``li``'s terms."""
        level = self.levels[li]
        return _penalized(terms, level.X.shape[0], level.ref.shape[1], self.k)

    def loss(self, li: int, pose, terms: Optional[_Terms] = None) -> float:
        """Objective on level ``li`` at the relative pose (its terms reused when given)."""
        if terms is None:
            terms = self.terms(li, pose, jacobian=False)
        value = self.photometric(li, terms)
        if self.geos[li] is not None:
            rg = _geo_residuals(self.geos[li], self.levels[li].K, pose[0], pose[1], False)[0]
            value += self.lam_g * _geo_loss(rg, self.cfg.geo_huber)
        return value

    def score(self, pose) -> tuple[float, int]:
        """(objective, valid pixels) at the finest level: how poses are compared."""
        li = len(self.levels) - 1
        terms = self.terms(li, pose, jacobian=False)
        return self.loss(li, pose, terms), terms.n_ok

    def step(self, li: int, pose, terms: _Terms, lam: float) -> Optional[torch.Tensor]:
        """LM increment [n_par] from the normal equations of the mean robust loss at
        ``pose`` (``terms`` with the Jacobian sums); None if singular."""
        cfg = self.cfg
        Rc, tc, _ = pose
        npix = max(self.levels[li].X.shape[0] * self.levels[li].ref.shape[1], 1)
        H = terms.H / npix
        g = terms.g / npix
        if self.geos[li] is not None:
            rg, Jg = _geo_residuals(self.geos[li], self.levels[li].K, Rc, tc)
            wg = _huber_weights(rg, cfg.geo_huber)
            Jg = Jg.reshape(-1, 6)
            JgW = (Jg * wg.reshape(-1)[:, None]).T * (self.lam_g / max(rg.numel(), 1))
            H[:6, :6] += JgW @ Jg
            g[:6] += JgW @ rg.reshape(-1)
        H = H + lam * torch.diag(H.diagonal().clamp_min(1e-12))
        if cfg.affine_brightness:  # weak prior keeps gain / bias near the current estimate
            H[6:, 6:] += torch.eye(2, dtype=H.dtype, device=H.device) * cfg.brightness_prior
        try:
            return -torch.linalg.solve(H, g)
        except RuntimeError:
            return None


def _apply(pose, delta: torch.Tensor, affine: bool):
    """Left-multiply the pose by exp(delta[:6]); delta[6:8] updates (log gain, bias)."""
    Rc, tc, abc = pose
    dR = so3_exp_torch(delta[3:6])
    return dR @ Rc, dR @ tc + delta[:3], (abc + delta[6:8] if affine else abc)


def _lm_level(prob: _GNProblem, li: int, pose, iterations: int, best: list, record):
    """Levenberg-Marquardt on level ``li`` from ``pose`` = (Rrel, trel, ab).

    A step is accepted only if it lowers the level's objective (else the damping grows
    tenfold and the step is retried). On the finest level every accepted pose is scored
    and ``best`` = [score, pose, pixels] updated. Returns (last accepted pose, steps)."""
    cfg, levels = prob.cfg, prob.levels
    is_finest = li == len(levels) - 1
    lam, steps, state = cfg.damping, 0, None
    for _ in range(iterations):
        if state is None:
            terms = prob.terms(li, pose)
            if terms.n_ok < cfg.min_valid:
                break
            state = (terms, prob.loss(li, pose, terms))
        terms, loss_c = state
        delta = prob.step(li, pose, terms, lam)
        if delta is None:
            break
        cand = _apply(pose, delta, cfg.affine_brightness)
        tn = prob.terms(li, cand)
        steps += 1
        loss_n = prob.loss(li, cand, tn) if tn.n_ok >= cfg.min_valid else math.inf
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


def refine_gauss_newton(query: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor,
                        K: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
                        cfg: Optional[WarpConfig] = None, geo: Optional[tuple] = None) -> WarpResult:
    """Robust GN/LM alignment of the query [H,W,C] to a reference render at (R0, t0).

    ``geo`` = (points [M,3] world, pixels [M,2] in this query's pixel coordinates) adds a
    robust reprojection term (weight ``cfg.geo_weight``) to the photometric one.

    rgb [H,W,C], depth [H,W], alpha [H,W] are the render at (R0, t0) with K [3,3] (the
    query's intrinsics, same size). Levels run coarse to fine; after every level and
    every finest-level step the pose is scored at full resolution on a fixed pixel set,
    and the best pose seen (the start included) is returned.
    """
    cfg = cfg or WarpConfig()
    dev = query.device
    dtype = torch.float64 if dev.type == "cpu" else torch.float32
    levels = _pyramid(query.float(), rgb.float(), depth.float(), alpha.float(), K.float(), cfg, cfg.levels, dtype)
    for level in levels:
        level.X, level.ref, level.query, level.K = (x.to(dtype) for x in (level.X, level.ref, level.query, level.K))
    finest = levels[-1]
    if finest.X.shape[0] < cfg.min_valid:
        return WarpResult(R0.clone(), t0.clone(), math.nan, math.nan, 0, int(finest.X.shape[0]), [])
    prob = _GNProblem(levels, cfg, geo, R0, t0, query.shape[1])
    pose = (torch.eye(3, dtype=dtype, device=dev), torch.zeros(3, dtype=dtype, device=dev),
            torch.zeros(2, dtype=dtype, device=dev))
    init_score, n_ok = prob.score(pose)
    best = [init_score, pose, n_ok]
    history: list = []
    record = (lambda p: history.append(_compose(p[0], p[1], R0, t0))) if cfg.record else None
    total = 0
    for li, its in enumerate(_level_iterations(cfg, len(levels))):
        pose, steps = _lm_level(prob, li, pose, its, best, record)
        total += steps
        if li < len(levels) - 1:
            _keep_best(best, pose, *prob.score(pose))
    loss_f, (Rrel, trel, ab), npx = best
    li = len(levels) - 1
    photo = prob.photometric(li, prob.terms(li, (Rrel, trel, ab), jacobian=False)) if prob.lam_g > 0 else loss_f
    R, t = _compose(Rrel, trel, R0, t0)
    return WarpResult(R, t, loss_f, init_score, total, npx, history, photo)


def _compose(Rrel: torch.Tensor, trel: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor):
    """World-to-camera pose of T_rel * T_0."""
    R0 = R0.to(Rrel)
    t0 = t0.to(Rrel)
    return (Rrel @ R0).float(), (Rrel @ t0 + trel).float()


# ---------------------------------------------------------------------- Adam (paper)


def refine_adam(query: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor,
                K: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
                cfg: Optional[WarpConfig] = None) -> WarpResult:
    """The paper's solver: Adam on a quaternion and a translation, L1 photometric loss
    over the warped reference pixels at full resolution; the best pose seen is kept."""
    cfg = cfg or WarpConfig()
    level = _pyramid(query.float(), rgb.float(), depth.float(), alpha.float(), K.float(), cfg, 1)[-1]
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], device=query.device, requires_grad=True)
    tr = torch.zeros(3, device=query.device, requires_grad=True)
    opt = torch.optim.Adam([q, tr], lr=cfg.adam_lr)
    C = level.ref.shape[1]
    best = None
    initial = math.nan
    history = []
    for it in range(cfg.adam_iterations + 1):
        Rrel = quat_to_rotmat_torch(q)
        Xq = level.X @ Rrel.T + tr
        z = Xq[:, 2]
        u = level.K[0, 0] * Xq[:, 0] / z.clamp_min(1e-6) + level.K[0, 2]
        v = level.K[1, 1] * Xq[:, 1] / z.clamp_min(1e-6) + level.K[1, 2]
        ok = (z > 1e-6) & (u >= 0) & (u <= level.width) & (v >= 0) & (v <= level.height)
        if int(ok.sum()) < cfg.min_valid:
            break
        s = _sample(level.query[:, :C], torch.stack([u, v], -1)[ok], level.width, level.height)
        loss = (s - level.ref[ok]).abs().mean()
        lf = float(loss.detach())
        if it == 0:
            initial = lf
        if best is None or lf < best[0]:
            best = (lf, Rrel.detach().clone(), tr.detach().clone(), int(ok.sum()))
        if it == cfg.adam_iterations:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
        if cfg.record:
            history.append(_compose(Rrel.detach().double(), tr.detach().double(), R0.double(), t0.double()))
    if best is None:
        return WarpResult(R0.clone(), t0.clone(), math.nan, math.nan, 0, 0, history)
    lf, Rrel, trel, npx = best
    R, t = _compose(Rrel.double(), trel.double(), R0.double(), t0.double())
    return WarpResult(R, t, lf, initial, cfg.adam_iterations, npx, history)


def refine(query, rgb, depth, alpha, K, R0, t0, cfg: Optional[WarpConfig] = None, geo=None) -> WarpResult:
    """Dispatch on ``cfg.solver`` (``geo``: optional 2D-3D matches, Gauss-Newton only)."""
    cfg = cfg or WarpConfig()
    if cfg.solver == "gn":
        return refine_gauss_newton(query, rgb, depth, alpha, K, R0, t0, cfg, geo)
    if cfg.solver == "adam":
        return refine_adam(query, rgb, depth, alpha, K, R0, t0, cfg)
    raise ValueError(f"unknown warp solver {cfg.solver!r} (gn or adam)")
