"""Front-to-back alpha compositing over pixel blocks, with an analytic backward pass.

For one pixel and its block's depth-ordered list i = 1..L:

    alpha_i = min(ALPHA_MAX, o_i exp(-q_i / 2)),  skipped (alpha_i = 0) if < 1/255
    T_i     = prod_{j < i} (1 - alpha_j)
    w_i     = alpha_i T_i  for the Gaussians before the first one with
              T_i (1 - alpha_i) <= T_MIN (that one and all later ones are dropped)
    out     = sum_i w_i v_i          (v: per-Gaussian channels)

q_i comes from one small matmul: with block-centred pixel coordinates (u, v),
log alpha = [1, u, v, u^2, uv, v^2] . k_i, where the six coefficients k_i of a
block-Gaussian pair hold log o_i, the conic and the centre relative to the block centre.
The backward pass uses, with g_i = <dL/dout, v_i> per slot,

    dL/d(log alpha_i) = w_i g_i - alpha_i / (1 - alpha_i) * sum_{j > i} w_j g_j

(zero where the 0.99 clamp is active) and maps d/dk back to the centre, the conic and
the opacity by the chain rule. The per-chunk weights are kept for the backward pass
when they fit ``STORE_BUDGET_BYTES`` and recomputed otherwise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .tiles import SubsetChunk, TilePlan

__all__ = ["ALPHA_MAX", "ALPHA_MIN", "T_MIN", "BASE_CHANNELS", "composite"]

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
#: per-Gaussian channels composited at every pixel: r, g, b, depth, 1 (-> alpha)
BASE_CHANNELS = 5
#: keep per-chunk weights for the backward pass up to this many bytes, else recompute
STORE_BUDGET_BYTES = 1024 * 2**20
# exp() of very negative numbers (and of -inf, the padding) takes a slow path and
# yields denormals, which slow down everything after; exp(-20) = 2e-9 is cut anyway
_LOG_ALPHA_FLOOR = -20.0


def _pixel_basis(block: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """[block^2, 6] basis [1, u, v, u^2, uv, v^2] at the block's pixel centres."""
    r = torch.arange(block, dtype=dtype, device=device) + 0.5 - block / 2
    v, u = torch.meshgrid(r, r, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    return torch.stack([torch.ones_like(u), u, v, u * u, u * v, v * v], dim=-1)


def _alpha_cut(dtype: torch.dtype) -> float:
    """Largest value below 1/255 in ``dtype`` (``threshold`` keeps x > cut)."""
    t = torch.tensor(ALPHA_MIN, dtype=dtype)
    return float(torch.nextafter(t, torch.zeros((), dtype=dtype)))


def _pack(means2d: Tensor, conics: Tensor, opacities: Tensor) -> Tensor:
    """[N, 6] rows (mx, my, a, b, c, log o) (o clamped to 1/255: listed ones are above)."""
    return torch.cat([means2d, conics, torch.log(opacities.clamp_min(ALPHA_MIN))[:, None]],
                     dim=1)


def _coefficients(ids: Tensor, pad: Tensor, centers: Tensor,
                  packed: Tensor) -> tuple[Tensor, Tensor]:
    """Coefficients k [B,6,L] of log alpha per pair (k0 = -inf on padding slots, so
    that their alpha is 0), and the gathered rows g [B,L,6]."""
    b_, l_ = ids.shape
    g = packed.index_select(0, ids.reshape(-1)).view(b_, l_, 6)
    mx = g[..., 0] - centers[:, 0:1]
    my = g[..., 1] - centers[:, 1:2]
    a, b, c, lo = g[..., 2], g[..., 3], g[..., 4], g[..., 5]
    amb = a * mx + b * my
    bmc = b * mx + c * my
    k0 = (lo - 0.5 * (mx * amb + my * bmc)).masked_fill_(pad, -math.inf)
    k = torch.stack([k0, amb, bmc, -0.5 * a, -b, -0.5 * c], dim=1)
    return k, g


def _coefficients_backward(dk: Tensor, g: Tensor, centers: Tensor) -> Tensor:
    """Chain rule from dk [B,6,L] to d(mx, my, a, b, c, log o) [B,L,6]."""
    mx = g[..., 0] - centers[:, 0:1]
    my = g[..., 1] - centers[:, 1:2]
    a, b, c = g[..., 2], g[..., 3], g[..., 4]
    dk0, dk1, dk2, dk3, dk4, dk5 = dk.unbind(1)
    amb = a * mx + b * my
    bmc = b * mx + c * my
    d_mx = a * dk1 + b * dk2 - amb * dk0
    d_my = b * dk1 + c * dk2 - bmc * dk0
    d_a = mx * dk1 - 0.5 * (mx * mx * dk0 + dk3)
    d_b = my * dk1 + mx * dk2 - mx * my * dk0 - dk4
    d_c = my * dk2 - 0.5 * (my * my * dk0 + dk5)
    return torch.stack([d_mx, d_my, d_a, d_b, d_c, dk0], dim=-1)


def _weights(k: Tensor, basis: Tensor, cut: float) -> tuple[Tensor, Tensor]:
    """Weights w [B,P,L] and the alphas in use [B,P,L] (0 where skipped or dropped)."""
    # bmm with an expanded basis: a broadcasting matmul is much slower on CPU
    alpha = torch.bmm(basis.expand(k.shape[0], -1, -1), k)
    alpha.clamp_(min=_LOG_ALPHA_FLOOR).exp_()
    alpha.clamp_(max=ALPHA_MAX)
    torch.nn.functional.threshold(alpha, cut, 0.0, inplace=True)  # alpha >= 1/255
    trans = torch.cumprod(torch.rsub(alpha, 1.0), dim=-1)  # T after each Gaussian
    keep = torch.empty_like(trans)
    torch.gt(trans, T_MIN, out=keep)
    alpha.mul_(keep)
    w = torch.empty_like(trans)
    w[..., 0] = 1.0
    w[..., 1:] = trans[..., :-1]
    w.mul_(alpha)
    return w, alpha


class _Setup:
    """Non-tensor state shared by the forward and backward passes."""

    def __init__(self, plan: TilePlan, mode: str, subsets: list[SubsetChunk | None] | None,
                 subset_size: int):
        self.plan = plan
        self.mode = mode  # "full" | "subset" | "none": where the features are composited
        self.subsets = subsets
        self.subset_size = subset_size


def _block_view(img: Tensor, plan: TilePlan) -> Tensor:
    """[Hp, Wp, C] padded image -> [BY, block, BX, block, C] view (any strides: only
    dimensions are split, so expanded gradients need no copy)."""
    bs = plan.block
    return img.unflatten(1, (plan.blocks_x, bs)).unflatten(0, (plan.blocks_y, bs))


def _forward_impl(means2d: Tensor, conics: Tensor, opacities: Tensor, base_vals: Tensor,
                  feat_vals: Tensor, st: _Setup, store: bool):
    plan = st.plan
    dtype, device = base_vals.dtype, base_vals.device
    bs, ppb = plan.block, plan.pixels_per_block
    hp, wp = plan.blocks_y * bs, plan.blocks_x * bs
    n_feat = feat_vals.shape[1]
    base_img = base_vals.new_zeros(hp, wp, BASE_CHANNELS)
    feat_img = feat_vals.new_zeros(hp, wp, n_feat) if st.mode == "full" else None
    sub_out = feat_vals.new_zeros(st.subset_size, n_feat) if st.mode == "subset" else None
    saved: list | None = [] if store else None
    if not plan.chunks:
        return base_img, feat_img, sub_out, saved
    basis = _pixel_basis(bs, dtype, device)
    cut = _alpha_cut(dtype)
    packed = _pack(means2d, conics, opacities)
    feats = feat_vals if st.mode != "none" and n_feat > 0 else None
    base5 = _block_view(base_img, plan)
    feat5 = _block_view(feat_img, plan) if feat_img is not None else None
    for ci, ch in enumerate(plan.chunks):
        b_, l_ = ch.ids.shape
        k, rows6 = _coefficients(ch.ids, ch.pad, ch.centers, packed)
        w, alpha = _weights(k, basis, cut)
        flat = ch.ids.reshape(-1)
        v = base_vals.index_select(0, flat).view(b_, l_, BASE_CHANNELS)
        base5[ch.block_y, :, ch.block_x] = torch.bmm(w, v).view(b_, bs, bs, BASE_CHANNELS)
        if feats is not None:
            f = feats.index_select(0, flat).view(b_, l_, n_feat)
            if feat5 is not None:
                feat5[ch.block_y, :, ch.block_x] = torch.bmm(w, f).view(b_, bs, bs, n_feat)
            else:
                sc = st.subsets[ci]
                if sc is not None:
                    wsub = w.view(b_ * ppb, l_).index_select(0, sc.rows.reshape(-1))
                    fs = torch.bmm(wsub.view(*sc.rows.shape, l_), f).view(-1, n_feat)
                    sub_out.index_copy_(0, sc.dest.reshape(-1)[sc.valid], fs[sc.valid])
        if saved is not None:
            saved.append((w, alpha, k, rows6))
    return base_img, feat_img, sub_out, saved


@dataclass
class _Backward:
    """What every chunk of one backward pass reads, and the accumulators it adds to."""

    st: _Setup
    base_vals: Tensor  # [M,5]
    feat_vals: Tensor  # [M,D]
    basis: Tensor  # [P,6]
    basis_t: Tensor  # [6,P]
    cut: float
    packed: Tensor | None  # [N,6] when a chunk's forward tensors must be recomputed
    gb5: Tensor  # base image gradient as [BY,block,BX,block,5]
    gf5: Tensor | None  # feature image gradient as blocks (mode "full")
    g_sub: Tensor | None  # [S+1,D] subset gradient with a zero padding row (mode "subset")
    d_small: Tensor  # [M,6+5] d(mx, my, a, b, c, log o) and d(base values)
    d_feats: Tensor  # [M,D]


def _backward_impl(means2d: Tensor, conics: Tensor, opacities: Tensor, base_vals: Tensor,
                   feat_vals: Tensor, st: _Setup, saved: list | None, g_base: Tensor,
                   g_feat: Tensor | None):
    """g_base: [Hp,Wp,5] gradient of the padded base image; g_feat: [Hp,Wp,D] (mode
    "full") or [P,D] (mode "subset") or None. Returns the gradients of means2d [M,2],
    conics [M,3], opacities [M], base_vals [M,5] and feat_vals [M,D]."""
    plan = st.plan
    dtype, device = base_vals.dtype, base_vals.device
    m = base_vals.shape[0]
    n_feat = feat_vals.shape[1]
    # one accumulator for d(mx, my, a, b, c, log o) and d(base values): one index_add
    d_small = base_vals.new_zeros(m, 6 + BASE_CHANNELS)
    d_feats = feat_vals.new_zeros(m, n_feat)
    use_feats = st.mode != "none" and n_feat > 0 and g_feat is not None
    if plan.chunks:
        basis = _pixel_basis(plan.block, dtype, device)
        g_sub = None
        if use_feats and st.mode == "subset":  # a zero row for the padding entries
            g_sub = torch.cat([g_feat, g_feat.new_zeros(1, n_feat)], dim=0)
        bw = _Backward(st, base_vals, feat_vals, basis, basis.transpose(0, 1).contiguous(), _alpha_cut(dtype),
                       _pack(means2d, conics, opacities) if saved is None or None in saved else None,
                       _block_view(g_base, plan),
                       _block_view(g_feat, plan) if use_feats and st.mode == "full" else None,
                       g_sub, d_small, d_feats)
        for ci, ch in enumerate(plan.chunks):
            _backward_chunk(bw, saved, ci, ch, use_feats)
    # d/dlog(o) -> d/do (Gaussians in the lists have o >= 1/255; the others get 0)
    d_opac = d_small[:, 5] / opacities.clamp_min(ALPHA_MIN)
    return d_small[:, 0:2], d_small[:, 2:5], d_opac, d_small[:, 6:], d_feats


def _backward_chunk(bw: _Backward, saved: list | None, ci: int, ch, use_feats: bool) -> None:
    """Add chunk ``ci``'s share to ``bw.d_small`` and ``bw.d_feats``; its saved forward
    tensors are released as they are used (a second backward recomputes them)."""
    b_, l_ = ch.ids.shape
    ppb = bw.st.plan.pixels_per_block
    entry = saved[ci] if saved is not None else None
    if entry is not None:
        w, alpha, k, rows6 = entry
        saved[ci] = None
    else:
        k, rows6 = _coefficients(ch.ids, ch.pad, ch.centers, bw.packed)
        w, alpha = _weights(k, bw.basis, bw.cut)
    flat = ch.ids.reshape(-1)
    v = bw.base_vals.index_select(0, flat).view(b_, l_, BASE_CHANNELS)
    go = bw.gb5[ch.block_y, :, ch.block_x].reshape(b_, ppb, BASE_CHANNELS)
    gw = torch.bmm(go, v.transpose(1, 2))  # dL/dw [B,P,L]
    d_v = torch.bmm(go.transpose(1, 2), w).transpose(1, 2)  # [B,L,5]
    if use_feats:
        _feature_backward(bw, ci, ch, w, gw, flat)
    dla = _dlog_alpha(gw, w, alpha)
    dk = torch.bmm(bw.basis_t.expand(b_, -1, -1), dla)  # [B,6,L]
    d_pair = torch.cat([_coefficients_backward(dk, rows6, ch.centers), d_v], dim=-1)
    bw.d_small.index_add_(0, flat, d_pair.view(-1, 6 + BASE_CHANNELS))


def _feature_backward(bw: _Backward, ci: int, ch, w: Tensor, gw: Tensor, flat: Tensor) -> None:
    """The feature channels of chunk ``ci``: adds their part of dL/dw to ``gw`` [B,P,L]
    (in place) and d(features) to ``bw.d_feats``."""
    b_, l_ = ch.ids.shape
    ppb = bw.st.plan.pixels_per_block
    n_feat = bw.feat_vals.shape[1]
    f = bw.feat_vals.index_select(0, flat).view(b_, l_, n_feat)
    if bw.gf5 is not None:
        gof = bw.gf5[ch.block_y, :, ch.block_x].reshape(b_, ppb, n_feat)
        gw.baddbmm_(gof, f.transpose(1, 2))
        bw.d_feats.index_add_(0, flat, torch.bmm(w.transpose(1, 2), gof).view(-1, n_feat))
    elif bw.st.subsets[ci] is not None:
        sc = bw.st.subsets[ci]
        rows = sc.rows.reshape(-1)
        wsub = w.view(b_ * ppb, l_).index_select(0, rows).view(*sc.rows.shape, l_)
        gs = bw.g_sub.index_select(0, sc.dest.reshape(-1)).view(*sc.rows.shape, n_feat)
        bw.d_feats.index_add_(0, flat, torch.bmm(wsub.transpose(1, 2), gs)
                              .view(-1, n_feat))
        gw.view(b_ * ppb, l_).index_add_(
            0, rows, torch.bmm(gs, f.transpose(1, 2)).view(-1, l_))


def _dlog_alpha(gw: Tensor, w: Tensor, alpha: Tensor) -> Tensor:
    """dL/dlog(alpha) [B,P,L] = w g - alpha / (1 - alpha) * suffix_sum(w g), 0 where the
    alpha clamp is active; ``gw`` (dL/dw) is overwritten."""
    wg = gw.mul_(w)
    suffix = torch.cumsum(wg, dim=-1)
    torch.sub(wg.sum(-1, keepdim=True), suffix, out=suffix)
    rho = torch.rsub(alpha, 1.0)
    torch.div(alpha, rho, out=rho)
    unclamped = torch.empty_like(alpha)
    torch.ne(alpha, ALPHA_MAX, out=unclamped)
    return wg.addcmul_(suffix, rho, value=-1.0).mul_(unclamped)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, base_vals, feat_vals, st, store):
        base_img, feat_img, sub_out, saved = _forward_impl(
            means2d, conics, opacities, base_vals, feat_vals, st, store)
        ctx.st, ctx.saved_chunks = st, saved
        ctx.save_for_backward(means2d, conics, opacities, base_vals, feat_vals)
        return _split_outputs(base_img, feat_img, sub_out, st)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_dsum, g_alpha, g_feat):
        means2d, conics, opacities, base_vals, feat_vals = ctx.saved_tensors
        st = ctx.st
        plan = st.plan
        hp, wp = plan.blocks_y * plan.block, plan.blocks_x * plan.block
        h, w = plan.height, plan.width
        g_base = base_vals.new_zeros(hp, wp, BASE_CHANNELS)
        for sl, g in ((slice(0, 3), g_rgb), (3, g_dsum), (4, g_alpha)):
            if g is not None:
                g_base[:h, :w, sl] = g
        if g_feat is not None and st.mode == "full" and (hp, wp) != (h, w):
            padded = g_feat.new_zeros(hp, wp, g_feat.shape[-1])
            padded[:h, :w] = g_feat
            g_feat = padded
        grads = _backward_impl(means2d, conics, opacities, base_vals, feat_vals, st,
                               ctx.saved_chunks, g_base, g_feat)
        return (*grads, None, None)


def _split_outputs(base_img: Tensor, feat_img: Tensor | None, sub_out: Tensor | None,
                   st: _Setup) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    plan = st.plan
    h, w = plan.height, plan.width
    base = base_img[:h, :w]
    rgb = base[..., :3].contiguous()
    dsum = base[..., 3].contiguous()
    alpha = base[..., 4].contiguous()
    if st.mode == "full":
        feat = feat_img if feat_img.shape[:2] == (h, w) else feat_img[:h, :w].contiguous()
    elif st.mode == "subset":
        feat = sub_out
    else:
        feat = base_img.new_zeros(0)
    return rgb, dsum, alpha, feat


def composite(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    base_vals: Tensor,
    feat_vals: Tensor,
    plan: TilePlan,
    mode: str = "full",
    subsets: list[SubsetChunk | None] | None = None,
    subset_size: int = 0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Composite per-Gaussian channels over the blocks of ``plan``.

    Args:
        means2d: [N,2] centres (pixels), conics: [N,3], opacities: [N] of all Gaussians;
            only those in the plan's lists are read (their opacities are >= 1/255).
        base_vals: [N,5] channels (r, g, b, depth, 1) composited at every pixel.
        feat_vals: [N,D] features (D may be 0).
        plan: from :func:`~gsplatloc.render.tiles.plan_tiles`.
        mode: "full" (features at every pixel), "subset" (at the pixels of ``subsets``,
            from :func:`~gsplatloc.render.tiles.plan_subset`) or "none".
        subset_size: P, the number of requested pixels in mode "subset".

    Returns:
        rgb [H,W,3] = sum w c, depth sum [H,W] = sum w z, alpha [H,W] = sum w, and the
        features: [H,W,D] ("full"), [P,D] ("subset") or an empty tensor ("none").
    """
    st = _Setup(plan, mode, subsets, subset_size)
    tensors = (means2d, conics, opacities, base_vals, feat_vals)
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        slots = plan.slots
        store = slots * 2 * base_vals.element_size() <= STORE_BUDGET_BYTES
        return _Composite.apply(*tensors, st, store)
    base_img, feat_img, sub_out, _ = _forward_impl(*tensors, st, store=False)
    return _split_outputs(base_img, feat_img, sub_out, st)
