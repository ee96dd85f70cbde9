"""The "cpp" backend of :func:`gsplatloc.render.rasterize`: compiled CPU rendering.

Two compiled passes of the extension (:mod:`gsplatloc.compiled`), each forward and
backward behind one :class:`torch.autograd.Function`:

* projection and SH colour (:func:`project_cpp`, ``csrc/project_cpu.cpp``; OpenMP over
  Gaussians): the EWA projection of :func:`.projection.project_gaussians` and the
  per-Gaussian RGB fused per Gaussian, with gradients to means, quats, scales and colors.
  It has no gradient for viewmat / K: when either requires grad, ``rasterize`` keeps the
  PyTorch autograd projection;
* tile binning and the front-to-back compositing (:func:`composite_cpp`,
  ``csrc/rasterize_cpu.cpp``; OpenMP over 16x16 tiles).

Same semantics as the torch backend (:mod:`.projection`, :mod:`.sh`, :mod:`.composite`,
:mod:`.tiles`): the outputs agree to float rounding (radii and visibility exactly, but
for a 3-sigma radius within rounding of an integer).
"""
from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ..compiled import extension

__all__ = ["composite_cpp", "project_cpp"]


class _Setup:
    """Non-tensor inputs of one composite: the listed Gaussians and the pixels."""

    def __init__(self, order: Tensor, radii: Tensor, pixel_slot: Tensor, width: int,
                 height: int, feat_rows: int):
        self.order, self.radii, self.pixel_slot = order, radii, pixel_slot
        self.width, self.height, self.feat_rows = width, height, feat_rows

    def tensors(self, means2d, conics, opacities, base_vals, feat_vals) -> list[Tensor]:
        return [means2d, conics, opacities, base_vals, feat_vals, self.order, self.radii,
                self.pixel_slot]


class _CompositeCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, base_vals, feat_vals, st):
        ctx.st = st
        ctx.save_for_backward(means2d, conics, opacities, base_vals, feat_vals)
        rgb, dsum, alpha, feat, *binning = extension().forward(
            st.tensors(means2d, conics, opacities, base_vals, feat_vals), st.width,
            st.height, st.feat_rows)
        ctx.binning = binning  # packed Gaussians, tile offsets and lists: binned once per step
        return rgb, dsum, alpha, feat

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_dsum, g_alpha, g_feat):
        means2d, conics, opacities, base_vals, feat_vals = ctx.saved_tensors
        st = ctx.st
        h, w = st.height, st.width
        empty = base_vals.new_zeros(0)  # a zero gradient
        g_out = [empty if g is None else g.to(base_vals.dtype).contiguous().view(-1)
                 for g in (g_rgb, g_dsum, g_alpha)]
        if g_feat is None or feat_vals.shape[1] == 0:
            g_feat = feat_vals.new_zeros(0)
        else:
            g_feat = g_feat.to(feat_vals.dtype).contiguous()
        grads = extension().backward(
            st.tensors(means2d, conics, opacities, base_vals, feat_vals), w, h,
            g_out, g_feat, ctx.binning)
        return (*grads, None)


def _pixel_slots(feature_pixels: Tensor, width: int,
                 height: int) -> tuple[Tensor, Tensor, int]:
    """[H*W] int32 row of every requested pixel in the composited subset (-1: not
    requested), [P] long: the subset row of each requested entry, and the row count."""
    pix = feature_pixels.to("cpu")
    if pix.numel() and (int(pix.min()) < 0 or int(pix.max()) >= width * height):
        raise ValueError("feature_pixels out of range [0, width * height)")
    uniq, inv = torch.unique(pix, return_inverse=True)
    slot = torch.full((width * height,), -1, dtype=torch.int32)
    slot[uniq] = torch.arange(uniq.numel(), dtype=torch.int32)
    return slot, inv, int(uniq.numel())


def composite_cpp(means2d: Tensor, conics: Tensor, opacities: Tensor, radii: Tensor,
                  depths: Tensor, active: Tensor, base_vals: Tensor, feat_vals: Tensor,
                  width: int, height: int, mode: str, feature_pixels: Tensor | None = None):
    """Composite with the compiled backend; the contract of :func:`.composite.composite`.

    Args:
        means2d [N,2], conics [N,3], opacities [N], radii [N] (int), depths [N]: of all
            Gaussians; ``active`` [N] bool selects the ones binned (visible, o >= 1/255).
        base_vals: [N,5] channels (r, g, b, depth, 1); feat_vals [N,D] (D may be 0).
        mode: "full" | "subset" (features at ``feature_pixels`` [P]) | "none".

    Returns:
        rgb [H,W,3], depth sum [H,W], alpha [H,W], features [H,W,D] | [P,D] | empty.
    """
    dtype = base_vals.dtype
    with torch.no_grad():  # the active Gaussians front to back (ties: by index)
        order = extension().depth_order(depths.detach().contiguous(), active.contiguous())
        radii_o = radii[order].to(dtype).contiguous()
    if mode == "none":
        feat_vals = feat_vals.new_zeros(feat_vals.shape[0], 0)
    slot, inv = torch.zeros(0, dtype=torch.int32), None
    rows = width * height
    if mode == "subset":
        slot, inv, rows = _pixel_slots(feature_pixels, width, height)
    st = _Setup(order, radii_o, slot, width, height, rows)
    tensors = [t.contiguous() for t in (means2d, conics, opacities, base_vals, feat_vals)]
    rgb, dsum, alpha, feat = _CompositeCpp.apply(*tensors, st)
    if mode == "full":
        feat = feat.view(height, width, -1)
    elif mode == "subset":
        feat = feat[inv]
    return rgb, dsum, alpha, feat


class _ProjectCpp(torch.autograd.Function):
    """Projection + SH colour of all Gaussians (``csrc/project_cpu.cpp``); gradients to
    means, quats, scales and colors (not to viewmat / K: they must not require grad)."""

    @staticmethod
    def forward(ctx, means, quats, scales, colors, viewmat, K, cam_center, cfg):
        ctx.cfg = cfg
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(means, quats, scales, colors, viewmat, K, cam_center)
        m2, conics, depths, radii, visible, rgb = extension().project_forward(
            means, quats, scales, colors, viewmat, K, cam_center, *cfg)
        ctx.mark_non_differentiable(radii, visible)
        return m2, conics, depths, radii, visible, rgb

    @staticmethod
    @once_differentiable
    def backward(ctx, g_m2, g_conics, g_depths, _g_radii, _g_visible, g_rgb):
        means, quats, scales, colors, viewmat, K, cam_center = ctx.saved_tensors
        empty = means.new_zeros(0)
        gs = [empty if g is None else g.to(means.dtype).contiguous()
              for g in (g_m2, g_conics, g_depths, g_rgb)]
        g_means, g_quats, g_scales, g_colors = extension().project_backward(
            means, quats, scales, colors, viewmat, K, cam_center, *ctx.cfg, *gs)
        need = ctx.needs_input_grad
        return (g_means if need[0] else None, g_quats if need[1] else None,
                g_scales if need[2] else None, g_colors if need[3] else None, None, None,
                None, None)


def project_cpp(means: Tensor, quats: Tensor, scales: Tensor, colors: Tensor, viewmat: Tensor,
                K: Tensor, width: int, height: int, sh_degree: int | None = None,
                near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3):
    """:func:`.projection.project_gaussians` and the per-Gaussian colour of
    :func:`.rasterize._gaussian_colors` in one compiled pass (forward and backward).

    Args:
        means [N,3], quats [N,4], scales [N,3]: as ``project_gaussians``; colors [N,3]
            RGB, or [N,K,3] SH coefficients of degree ``sh_degree`` (rgb =
            max(SH + 0.5, 0) towards camera centre -> mean).
        viewmat [4,4], K [3,3]: constants here (no gradient; the caller keeps the torch
            projection when they require grad).

    Returns:
        (:class:`.projection.Projection`, rgb [N,3]), in the dtype of ``means``.
    """
    from .projection import Projection

    dtype = means.dtype
    tensors = [t.to(dtype).contiguous() for t in (means, quats, scales, colors)]
    viewmat, K = (t.detach().to(dtype).contiguous() for t in (viewmat, K))
    # the camera centre exactly as _gaussian_colors computes it (a mean placed at it
    # then has the zero direction in both)
    cam_center = (-(viewmat[:3, :3].transpose(0, 1) @ viewmat[:3, 3])).contiguous()
    cfg = (-1 if sh_degree is None else int(sh_degree), int(width), int(height),
           float(near_plane), float(far_plane), float(eps2d))
    m2, conics, depths, radii, visible, rgb = _ProjectCpp.apply(*tensors, viewmat, K,
                                                                cam_center, cfg)
    return Projection(means2d=m2, conics=conics, depths=depths, radii=radii,
                      visible=visible), rgb
