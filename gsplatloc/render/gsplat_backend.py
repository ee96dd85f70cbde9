"""The "gsplat" backend of :func:`gsplatloc.render.rasterize`: gsplat's CUDA kernels.

Nothing here imports gsplat at module level: ``import gsplatloc`` (and
``gsplatloc.render``) never loads it. gsplat is the optional extra
``pip install 'gsplatloc[cuda]'``; its wheel carries CUDA sources that torch compiles on
first use (minutes, once per machine; nvcc and ninja must be present). :func:`gsplat_status`
imports gsplat and loads that extension once per process and caches the answer.

One render is gsplat's own pipeline for a single pinhole camera, called through its
public building blocks -- the same ones ``gsplat.rasterization()`` composes
(``fully_fused_projection``, ``spherical_harmonics``, ``isect_tiles``,
``isect_offset_encode``, ``rasterize_to_pixels``) -- rather than through
``rasterization()`` itself, for two reasons:

* densification reads ``out.means2d.grad`` [N,2]; ``rasterization()`` only exposes the
  [1,N,2] projection output, and a view of it taken afterwards never receives a gradient.
  Here the [N,2] tensor returned IS the one the rasterizer consumes;
* channels: gsplat instantiates its kernels for 1,2,3,4,5,8,9,16,17,32,33,64,65,... channels
  and pads any other count to the next power of two, so RGB + depth + 64 features (68)
  would run as 128. Two passes of exactly supported sizes -- RGB + depth (4) and the
  features (D; 64 for XFeat) -- do 68 channels of work instead.

Semantics against the PyTorch backend (same 3DGS model: EWA projection with the 1.3x
tangent clamp, ``eps2d`` dilation, 16x16 tiles, depth-sorted front-to-back compositing,
alpha < 1/255 skipped, stop before T <= 1e-4, pixel (u, v) evaluated at (u+0.5, v+0.5)):

* alpha is clamped at 0.999 (gsplat), not 0.99 (3DGS / torch backend): pixels where
  ``opacity * G > 0.99`` differ. Identical for opacities <= 0.99.
* tile culling: gsplat bins a Gaussian into the tiles of its opacity-aware bounding box
  (the exact extent of {alpha >= 1/255}, at most 3.33 sigma); the torch backend into the
  tiles of a 3-sigma square (3DGS). So for opacities above e^4.5/255 = 0.353 gsplat also
  renders the faint fringe between 3 and 3.33 sigma (alpha < 0.011) where it spills into
  tiles outside the 3-sigma square. Identical for opacities <= 0.353.
* ``visible`` follows gsplat's culling: it also excludes Gaussians with opacity < 1/255
  and uses the tight box for the image test, so it can differ from the torch backend at
  image borders. ``radii`` uses the torch backend's convention (ceil of 3 sigma of the
  major axis, from the same 2D covariance), 0 where not visible.
* ``means2d`` is 0 for Gaussians that are not visible (the torch backend keeps their
  projection when they are only off-image); ``depths`` is the camera z of every centre.
* depth: gsplat's "ED" normalisation, sum(w z) / max(alpha, 1e-10), is the torch
  backend's; features are composited over 0 and ``background`` is added to RGB only.
* float32 only (fast-math ``__expf``): inputs of other dtypes are cast, outputs are
  float32. No gradient to ``K`` (gsplat's projection does not differentiate it);
  gradients reach means, quats, scales, opacities, colours / SH, features, background
  and ``viewmat``.
* ``feature_pixels``: the full feature map is rendered and the pixels gathered (the torch
  backend composites only those pixels); values are the same.
"""
from __future__ import annotations

import contextlib
import math
import re
from typing import Optional

import torch
from torch import Tensor

from .output import RenderOutput

__all__ = ["MIN_VERSION", "TILE_SIZE", "gsplat_status", "rasterize_gsplat"]

#: the gsplat API used here (radii [C,N,2], isect_tiles(n_images=...)) is gsplat 1.5's
MIN_VERSION = (1, 5)
TILE_SIZE = 16

_STATUS: Optional[tuple[bool, str]] = None


def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", text)[:3])


def _probe() -> tuple[bool, str]:
    if not torch.cuda.is_available():
        return False, "CUDA is not available"
    try:
        import gsplat
    except ImportError as e:
        return False, f"gsplat is not installed ({e}); pip install 'gsplatloc[cuda]'"
    except Exception as e:  # a broken installation
        return False, f"gsplat failed to import ({type(e).__name__}: {_first_line(e)})"
    version = str(getattr(gsplat, "__version__", "0"))
    if _version_tuple(version) < MIN_VERSION:
        need = ".".join(map(str, MIN_VERSION))
        return False, f"gsplat {version} is too old (gsplatloc needs gsplat >= {need})"
    try:
        # builds the CUDA extension on first use (torch JIT), then loads it
        from gsplat.cuda._backend import _C
    except Exception as e:
        return False, (f"gsplat {version}: its CUDA extension failed to build or load "
                       f"({type(e).__name__}: {_first_line(e)})")
    if _C is None:
        return False, f"gsplat {version}: no CUDA extension (no CUDA toolkit / nvcc found to build it)"
    return True, f"gsplat {version}"


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else "")[:300]


def gsplat_status() -> tuple[bool, str]:
    """(usable, description): whether gsplat imports and its CUDA extension loads.

    Probed once per process (the first call on a new machine compiles gsplat's CUDA
    code, which takes minutes) and cached.
    """
    global _STATUS
    if _STATUS is None:
        _STATUS = _probe()
    return _STATUS


@torch.no_grad()
def _radii_3sigma(conics: Tensor, visible: Tensor) -> Tensor:
    """[N] int32 screen radius in the torch backend's convention (ceil(3 sqrt(lambda_max))
    with 3DGS's lambda formula) from gsplat's conics (the inverse dilated 2D covariance)."""
    a, b, c = conics.unbind(-1)
    det = 1.0 / (a * c - b * b)  # det of the covariance = 1 / det of its inverse
    sxx, syy = c * det, a * det
    mid = 0.5 * (sxx + syy)
    lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
    r = torch.ceil(3.0 * torch.sqrt(lam.clamp_min(0)))
    return torch.where(visible, r, torch.zeros_like(r)).to(torch.int32)


def rasterize_gsplat(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
                     viewmat: Tensor, K: Tensor, width: int, height: int, features: Optional[Tensor],
                     background: Optional[Tensor], sh_degree: Optional[int], feature_pixels: Optional[Tensor],
                     near_plane: float, far_plane: float, eps2d: float):
    """Render one camera with gsplat; arguments and result as :func:`rasterize`
    (validated there; tensors on one CUDA device, N > 0). See the module docstring for
    the differences to the torch backend."""
    with torch.cuda.device(means.device) if means.is_cuda else contextlib.nullcontext():
        return _render(means, quats, scales, opacities, colors, viewmat, K, width, height, features, background,
                       sh_degree, feature_pixels, near_plane, far_plane, eps2d)


def _render(means, quats, scales, opacities, colors, viewmat, K, width, height, features, background, sh_degree,
            feature_pixels, near_plane, far_plane, eps2d):
    """:func:`rasterize_gsplat` on the current CUDA device: gsplat's projection, tile
    intersection and rasterization, arguments packed in gsplat's order."""
    from gsplat import fully_fused_projection, isect_offset_encode, isect_tiles, rasterize_to_pixels

    dev = means.device
    f32 = torch.float32
    means_ = means.to(f32)
    opac = opacities.to(device=dev, dtype=f32)
    vm = viewmat.to(device=dev, dtype=f32)
    Kf = K.to(device=dev, dtype=f32)
    radii2, m2_raw, depths_g, conics, _ = fully_fused_projection(
        means_, None, quats.to(f32), scales.to(f32), vm[None], Kf[None], width, height,
        eps2d=eps2d, near_plane=near_plane, far_plane=far_plane, packed=False, opacities=opac,
    )  # radii [1,N,2] int32 (0: culled), means2d [1,N,2], depths [1,N], conics [1,N,3]
    visible = (radii2[0] > 0).all(dim=-1)
    # gsplat leaves culled entries uninitialised: zero them. This [N,2] tensor is what the
    # rasterizer consumes, so its .grad (retain_grad) is the screen-space gradient.
    means2d = torch.where(visible[:, None], m2_raw[0], torch.zeros_like(m2_raw[0]))
    R, t = vm[:3, :3], vm[:3, 3]
    z = means_ @ R[2] + t[2]  # [N] camera depth of every centre (differentiable)

    rgb_g = _gaussian_rgb(means_, colors, R, t, sh_degree, visible)
    tiles_w = math.ceil(width / TILE_SIZE)
    tiles_h = math.ceil(height / TILE_SIZE)
    _, isect_ids, flatten_ids = isect_tiles(means2d[None].detach(), radii2, depths_g, TILE_SIZE, tiles_w,
                                            tiles_h, packed=False)
    offsets = isect_offset_encode(isect_ids, 1, tiles_w, tiles_h)
    m2b, opb = means2d[None], opac[None]

    base = torch.cat([rgb_g, z[:, None]], dim=1)[None]  # [1,N,4]: r, g, b, depth
    img, alpha = rasterize_to_pixels(m2b, conics, base, opb, width, height, TILE_SIZE, offsets,
                                     flatten_ids, packed=False)
    rgb = img[0, ..., :3]
    alpha = alpha[0, ..., 0]
    depth = img[0, ..., 3] / alpha.clamp_min(1e-10)
    if background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * background.to(device=dev, dtype=f32)

    feats = None
    if features is not None:
        feats = _render_features(m2b, conics, opb, features, feature_pixels, width, height, offsets, flatten_ids)
    return RenderOutput(rgb=rgb, features=feats, depth=depth, alpha=alpha,
                        radii=_radii_3sigma(conics[0], visible), visible=visible,
                        means2d=means2d, depths=z)


def _gaussian_rgb(means: Tensor, colors: Tensor, R: Tensor, t: Tensor, sh_degree: Optional[int],
                  visible: Tensor) -> Tensor:
    """[N,3] float32 RGB per Gaussian: the colours, or gsplat's SH towards the camera
    centre of world-to-camera (R [3,3], t [3]), max(SH + 0.5, 0)."""
    from gsplat import spherical_harmonics

    if sh_degree is None:
        return colors.to(torch.float32)
    cam_center = -(R.transpose(0, 1) @ t)
    sh = spherical_harmonics(sh_degree, means - cam_center, colors.to(torch.float32), masks=visible)
    return torch.clamp_min(sh + 0.5, 0.0)


def _render_features(m2b: Tensor, conics: Tensor, opb: Tensor, features: Tensor, feature_pixels: Optional[Tensor],
                     width: int, height: int, offsets: Tensor, flatten_ids: Tensor) -> Tensor:
    """Features [H,W,D] (or [P,D] at ``feature_pixels``) composited by gsplat over the
    tile lists of the colour pass (m2b [1,N,2], conics [1,N,3], opb [1,N])."""
    from gsplat import rasterize_to_pixels

    dev, d = m2b.device, int(features.shape[1])
    if d == 0:
        shape = (int(feature_pixels.shape[0]), 0) if feature_pixels is not None else (height, width, 0)
        return torch.zeros(shape, device=dev, dtype=torch.float32)
    fimg, _ = rasterize_to_pixels(m2b, conics, features.to(torch.float32)[None], opb, width, height, TILE_SIZE,
                                  offsets, flatten_ids, packed=False)
    feats = fimg[0]
    if feature_pixels is not None:
        feats = feats.reshape(-1, d).index_select(0, feature_pixels.to(dev))
    return feats
