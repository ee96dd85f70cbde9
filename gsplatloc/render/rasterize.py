"""``rasterize``: the one functional entry point of the Gaussian rasterizer.

Two backends behind one contract:

* "torch": plain PyTorch (any device): EWA projection with autograd
  (:mod:`.projection`), 16x16 tile binning (:mod:`.tiles`) and front-to-back compositing
  with an analytic backward pass (:mod:`.composite`).
* "cpp": the same pipeline compiled in C++/OpenMP for CPU tensors (:mod:`.cpp_backend`;
  built on first use): projection with SH colours, tile binning and compositing,
  forward and backward (the projection in torch autograd when viewmat or K requires
  grad).
* "gsplat": gsplat's CUDA kernels (:mod:`.gsplat_backend`; the optional extra
  ``gsplatloc[cuda]``), for CUDA tensors. Its few semantic differences (alpha clamp
  0.999, opacity-aware tile culling, float32) are listed in that module.

``backend="auto"`` (the default) picks gsplat for CUDA tensors when gsplat imports and
its CUDA extension loads (probed once per process), cpp for CPU tensors when the
extension builds and loads (once per process; else one RuntimeWarning), else torch.
The environment variable ``GSPLATLOC_RENDER_BACKEND`` (auto | torch | cpp | gsplat)
sets what "auto" means; ``torch`` also disables gsplat and cpp altogether (an explicit
``backend="gsplat"`` or ``"cpp"`` then raises), a switch for machines where first-use
compilation must not run. gsplat is never imported, and nothing is compiled, by
``import gsplatloc`` or ``gsplatloc.render``.
"""
from __future__ import annotations

import os
import warnings

import torch
from torch import Tensor

from ..errors import GsplatlocError
from .composite import ALPHA_MIN, composite
from .cpp_backend import composite_cpp, project_cpp
from ..compiled import cpp_status
from .gsplat_backend import gsplat_status, rasterize_gsplat
from .output import RenderOutput
from .projection import project_gaussians
from .sh import eval_sh, num_sh_bases
from .tiles import plan_subset, plan_tiles

__all__ = ["BACKENDS", "BACKEND_ENV", "BackendUnavailableError", "RenderOutput", "rasterize",
           "resolve_backend"]

BACKENDS = ("auto", "torch", "cpp", "gsplat")
#: environment variable that sets what backend="auto" means (auto | torch | cpp | gsplat)
BACKEND_ENV = "GSPLATLOC_RENDER_BACKEND"
#: compositing block (pixels); 16x16-tile semantics are kept whatever the block size
BLOCK_SIZE = 8


class BackendUnavailableError(GsplatlocError, NotImplementedError):
    """The requested render backend cannot run here (gsplat: no CUDA tensors, gsplat
    missing or its CUDA extension not built; cpp: not CPU tensors or the extension did
    not build; either disabled by ``GSPLATLOC_RENDER_BACKEND=torch``)."""


_warned_fallback = False


def _env_backend() -> str:
    value = os.environ.get(BACKEND_ENV, "").strip().lower() or "auto"
    if value not in BACKENDS:
        raise ValueError(f"{BACKEND_ENV}={value!r}: expected one of {BACKENDS}")
    return value


def resolve_backend(backend: str = "auto", device=None) -> str:
    """The backend :func:`rasterize` uses for tensors on ``device``: "torch", "cpp" or
    "gsplat".

    "auto" -> ``GSPLATLOC_RENDER_BACKEND`` if set to torch / cpp / gsplat, else gsplat on
    CUDA when it is usable (see :func:`gsplat_status`), cpp on CPU when the compiled
    backend builds and loads (see :func:`gsplatloc.compiled.cpp_status`), else torch (a
    one-time warning says why not). An explicit "gsplat" or "cpp" that cannot run raises
    :class:`BackendUnavailableError`.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    env = _env_backend()
    device = torch.device("cpu" if device is None else device)
    if backend == "auto":
        backend = env
    if backend == "torch":
        return "torch"
    if backend in ("gsplat", "cpp"):
        _require(backend, device, env)
        return backend
    if device.type == "cpu":
        return "cpp" if cpp_status()[0] else "torch"
    if device.type != "cuda":
        return "torch"
    ok, why = gsplat_status()
    if ok:
        return "gsplat"
    global _warned_fallback
    if not _warned_fallback:
        _warned_fallback = True
        warnings.warn(f"gsplatloc: rendering CUDA tensors with the PyTorch backend ({why})",
                      RuntimeWarning, stacklevel=3)
    return "torch"


def _require(backend: str, device: torch.device, env: str) -> None:
    """Raise :class:`BackendUnavailableError` unless the explicit ``backend`` can run."""
    if backend == "gsplat" and device.type != "cuda":
        raise BackendUnavailableError(
            f"backend='gsplat' needs CUDA tensors (these are on {device}) and the optional "
            "gsplat package (pip install 'gsplatloc[cuda]'); use backend='torch' or 'auto'")
    if backend == "cpp" and device.type != "cpu":
        raise BackendUnavailableError(
            f"backend='cpp' needs CPU tensors (these are on {device}); use backend='auto'")
    if env == "torch":
        raise BackendUnavailableError(f"backend={backend!r} is disabled by {BACKEND_ENV}=torch")
    ok, why = gsplat_status() if backend == "gsplat" else cpp_status()
    if not ok:
        raise BackendUnavailableError(f"backend={backend!r} cannot run: {why}")


def _check_inputs(means, quats, scales, opacities, colors, viewmat, K, features,
                  background, sh_degree, feature_pixels, width, height) -> None:
    n = means.shape[0]
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [N,3], got {tuple(means.shape)}")
    if tuple(quats.shape) != (n, 4):
        raise ValueError(f"quats must be [N,4], got {tuple(quats.shape)}")
    if tuple(scales.shape) != (n, 3):
        raise ValueError(f"scales must be [N,3], got {tuple(scales.shape)}")
    if tuple(opacities.shape) != (n,):
        raise ValueError(f"opacities must be [N], got {tuple(opacities.shape)}")
    if sh_degree is None:
        if tuple(colors.shape) != (n, 3):
            raise ValueError(f"colors must be [N,3] (or pass sh_degree), got "
                             f"{tuple(colors.shape)}")
    else:
        if colors.dim() != 3 or colors.shape[0] != n or colors.shape[2] != 3 \
                or colors.shape[1] < num_sh_bases(sh_degree):
            raise ValueError(f"SH colors of degree {sh_degree} must be [N,K>="
                             f"{num_sh_bases(sh_degree)},3], got {tuple(colors.shape)}")
    if tuple(viewmat.shape) != (4, 4):
        raise ValueError(f"viewmat must be [4,4], got {tuple(viewmat.shape)}")
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be [3,3], got {tuple(K.shape)}")
    if features is not None and (features.dim() != 2 or features.shape[0] != n):
        raise ValueError(f"features must be [N,D], got {tuple(features.shape)}")
    if background is not None and tuple(background.shape) != (3,):
        raise ValueError(f"background must be [3], got {tuple(background.shape)}")
    if feature_pixels is not None and (feature_pixels.dim() != 1
                                       or feature_pixels.dtype != torch.long):
        raise ValueError("feature_pixels must be a 1-D LongTensor of flat indices v*W+u")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    features: Tensor | None = None, background: Tensor | None = None,
    *,
    sh_degree: int | None = None,
    feature_pixels: Tensor | None = None,
    near_plane: float = 0.01, far_plane: float = 1e10,
    eps2d: float = 0.3,
    backend: str = "auto",
) -> RenderOutput:
    """Render 3D Gaussians into one pinhole camera (3DGS semantics), differentiably.

    Args:
        means: [N,3] world positions.
        quats: [N,4] rotations (w, x, y, z), need not be unit.
        scales: [N,3] linear (not log) scales.
        opacities: [N] in [0,1].
        colors: [N,3] RGB, or [N,K,3] SH coefficients when ``sh_degree`` is given
            (evaluated in the direction camera centre -> mean; rgb = max(SH + 0.5, 0)).
        viewmat: [4,4] world-to-camera (x_cam = R X + t). Gradients flow to it when it
            requires grad.
        K: [3,3] intrinsics; pixel (u, v) is evaluated at image point (u + 0.5, v + 0.5)
            and a camera point projects to (fx X/Z + cx, fy Y/Z + cy).
        width, height: image size W, H.
        features: [N,D] per-Gaussian features (any D, including 0), or None.
        background: [3] RGB background, or None (black).
        sh_degree: SH degree of ``colors`` (0..3), or None for plain RGB.
        feature_pixels: [P] long flat pixel indices v*W+u; when given, features are
            composited at these pixels only and ``out.features`` is [P,D].
        near_plane, far_plane: depth range; Gaussians outside are culled.
        eps2d: dilation added to the diagonal of every 2D covariance (pixels^2).
        backend: "auto" | "torch" | "cpp" | "gsplat" (see :func:`resolve_backend`). torch
            and cpp agree to float rounding; the differences of gsplat are listed in
            :mod:`gsplatloc.render.gsplat_backend`.

    Returns:
        :class:`RenderOutput` (rgb [H,W,3], features [H,W,D] | [P,D] | None,
        depth [H,W], alpha [H,W], radii [N], visible [N], means2d [N,2], depths [N]).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    width, height = int(width), int(height)
    _check_inputs(means, quats, scales, opacities, colors, viewmat, K, features,
                  background, sh_degree, feature_pixels, width, height)
    chosen = resolve_backend(backend, means.device)
    if chosen == "gsplat" and means.shape[0] > 0:
        return rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width,
                                height, features, background, sh_degree, feature_pixels,
                                near_plane, far_plane, eps2d)
    return _rasterize_local(means, quats, scales, opacities, colors, viewmat, K, width,
                            height, features, background, sh_degree, feature_pixels,
                            near_plane, far_plane, eps2d, use_cpp=chosen == "cpp")


def _gaussian_colors(means, colors, viewmat, sh_degree, dtype) -> Tensor:
    """[N,3] RGB per Gaussian: the colours, or SH evaluated towards the camera."""
    if sh_degree is None:
        return colors.to(dtype)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    cam_center = -(R.transpose(0, 1) @ t)
    sh = eval_sh(sh_degree, colors.to(dtype), means - cam_center)
    return torch.clamp_min(sh + 0.5, 0.0)


def _rasterize_local(means, quats, scales, opacities, colors, viewmat, K, width, height,
                     features, background, sh_degree, feature_pixels, near_plane,
                     far_plane, eps2d, use_cpp=False) -> RenderOutput:
    """The torch and cpp backends: projection and SH colours, then compositing.

    cpp projects and evaluates the colours in compiled code too (``project_cpp``) unless
    viewmat or K requires grad (the compiled pass has no gradient for them); otherwise
    both are torch autograd.
    """
    dtype = means.dtype
    K = K.to(dtype)
    viewmat = viewmat.to(dtype)
    opacities = opacities.to(dtype)
    if use_cpp and not (viewmat.requires_grad or K.requires_grad):
        proj, rgb_g = project_cpp(means, quats, scales, colors, viewmat, K, width, height,
                                  sh_degree=sh_degree, near_plane=near_plane,
                                  far_plane=far_plane, eps2d=eps2d)
    else:
        proj = project_gaussians(means, quats, scales, viewmat, K, width, height,
                                 near_plane=near_plane, far_plane=far_plane, eps2d=eps2d)
        rgb_g = _gaussian_colors(means, colors, viewmat, sh_degree, dtype)
    # Only Gaussians that can reach alpha >= 1/255 somewhere are binned; the lists hold
    # indices into the full arrays, so that nothing [N, D]-sized is gathered or scattered.
    active = proj.visible & (opacities.detach() >= ALPHA_MIN)
    z = proj.depths
    base_vals = torch.cat([rgb_g, z[:, None], torch.ones_like(z)[:, None]], dim=1)
    if features is None:
        mode, feat_vals = "none", base_vals.new_zeros(base_vals.shape[0], 0)
    else:
        mode = "full" if feature_pixels is None else "subset"
        feat_vals = features.to(dtype)
    if use_cpp:
        rgb, dsum, alpha, feats = composite_cpp(
            proj.means2d, proj.conics, opacities, proj.radii, z, active, base_vals,
            feat_vals, width, height, mode, feature_pixels)
    else:
        rgb, dsum, alpha, feats = _composite_torch(proj, opacities, active, base_vals,
                                                   feat_vals, width, height, mode,
                                                   feature_pixels)
    if background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * background.to(dtype)
    depth = dsum / alpha.clamp_min(1e-10)
    return RenderOutput(rgb=rgb, features=feats if mode != "none" else None, depth=depth,
                        alpha=alpha, radii=proj.radii, visible=proj.visible,
                        means2d=proj.means2d, depths=proj.depths)


def _composite_torch(proj, opacities, active, base_vals, feat_vals, width, height, mode,
                     feature_pixels):
    device = base_vals.device
    idx = torch.nonzero(active).squeeze(1)
    with torch.no_grad():
        plan = plan_tiles(proj.means2d[idx], proj.radii[idx], proj.depths[idx], width,
                          height, conics=proj.conics[idx], opacities=opacities[idx],
                          block=BLOCK_SIZE, slot_budget=_slot_budget(device), index=idx)
    subsets = None
    subset_size = 0
    if mode == "subset":
        subsets = plan_subset(plan, feature_pixels.to(device))
        subset_size = int(feature_pixels.shape[0])
    return composite(proj.means2d, proj.conics, opacities, base_vals, feat_vals, plan,
                     mode=mode, subsets=subsets, subset_size=subset_size)


def _slot_budget(device: torch.device) -> int:
    """Pixel-Gaussian slots per chunk: cache-sized on CPU, larger on GPUs."""
    return (1 << 20) if device.type == "cpu" else (1 << 24)
