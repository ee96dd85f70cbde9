"""Tile binning: depth-ordered Gaussian lists per pixel block, grouped into chunks.

Semantics (3DGS / gsplat): a Gaussian may contribute to a pixel only if the pixel's
16x16 tile is inside the Gaussian's 3-sigma tile rectangle, tiles
floor((m - r) / 16) .. ceil((m + r) / 16) - 1 clipped to the image (r: the integer
radius). Lists are sorted front to back by camera depth.

Two exact accelerations, which change no output:

- compositing runs on ``block`` x ``block`` pixel blocks (block divides 16), each with
  the sub-list of its tile's Gaussians that can reach it;
- a Gaussian is left out of a block when no pixel centre of the block lies in the
  bounding box of its ellipse {alpha >= 1/255} = {q <= 2 ln(255 o)}: such a Gaussian
  is skipped at every pixel of the block anyway (alpha < 1/255), and skipped Gaussians
  do not change the transmittance.

Blocks are sorted by list length and grouped into chunks of similar length, padded to
a common length L and bounded to about ``slot_budget`` pixel-Gaussian slots
(B blocks x block^2 pixels x L).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["TILE_SIZE", "Chunk", "SubsetChunk", "TilePlan", "plan_tiles", "plan_subset"]

TILE_SIZE = 16
_ALPHA_MIN = 1.0 / 255.0


@dataclass
class Chunk:
    """A group of pixel blocks with padded Gaussian lists.

    Attributes:
        block_x, block_y: [B] long block coordinates in the block grid.
        ids: [B, L] long, Gaussian indices front to back (index 0 where padded).
        pad: [B, L] bool, True on padding slots (always after the real entries).
        centers: [B, 2] block centres in pixels (x, y), in the Gaussians' dtype.
    """

    block_x: Tensor
    block_y: Tensor
    ids: Tensor
    pad: Tensor
    centers: Tensor


@dataclass
class SubsetChunk:
    """The requested feature pixels that fall in one chunk's blocks.

    Attributes:
        rows: [B, S] long, row b * block^2 + p into the chunk's [B*block^2, L] weights
            (0 for padding).
        dest: [B, S] long, position in the [P] subset output (P for padding).
        valid: [B*S] bool, flattened non-padding mask.
    """

    rows: Tensor
    dest: Tensor
    valid: Tensor


@dataclass
class TilePlan:
    """Binning of one camera's Gaussians.

    Attributes:
        width, height: image size.
        block: compositing block size in pixels (divides 16).
        blocks_x, blocks_y: block grid size.
        num_gaussians: M, the number of Gaussians binned.
        chunks: :class:`Chunk` list covering every non-empty block once.
        chunk_of_block: [blocks_y * blocks_x] long chunk index per block (-1: empty).
        slot_in_chunk: [blocks_y * blocks_x] long position in its chunk (-1: empty).
    """

    width: int
    height: int
    block: int
    blocks_x: int
    blocks_y: int
    num_gaussians: int
    chunks: list[Chunk]
    chunk_of_block: Tensor
    slot_in_chunk: Tensor

    @property
    def pixels_per_block(self) -> int:
        return self.block * self.block

    @property
    def slots(self) -> int:
        """Padded pixel-Gaussian slots over all chunks."""
        return sum(c.ids.numel() for c in self.chunks) * self.pixels_per_block

    def list_lengths(self) -> Tensor:
        """[blocks_y * blocks_x] unpadded list length per block."""
        n = torch.zeros(self.blocks_x * self.blocks_y, dtype=torch.long,
                        device=self.chunk_of_block.device)
        for c in self.chunks:
            n[c.block_y * self.blocks_x + c.block_x] = (~c.pad).sum(1)
        return n


def _blocks_meeting(c: Tensor, e: Tensor, block: int, n_max: int) -> tuple[Tensor, Tensor]:
    """Range [b0, b1) of blocks whose pixel centres b*block + 0.5 .. b*block + block - 0.5
    meet the interval [c - e, c + e], clipped to [0, n_max]."""
    b0 = torch.ceil((c - e + 0.5) / block - 1).clamp(0, n_max).long()
    b1 = torch.floor((c + e - 0.5) / block + 1).clamp(0, n_max).long()
    return b0, b1


def plan_tiles(
    means2d: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    conics: Tensor | None = None,
    opacities: Tensor | None = None,
    block: int = 8,
    slot_budget: int = 1 << 20,
    pad_multiple: int = 8,
    index: Tensor | None = None,
) -> TilePlan:
    """Bin Gaussians into pixel blocks (16x16-tile semantics) and group them in chunks.

    Args:
        means2d: [M,2] projected centres (pixels); only read, never differentiated.
        radii: [M] integer screen radii (> 0 for every Gaussian given).
        depths: [M] camera depths, the front-to-back order.
        width, height: image size.
        conics: [M,3] conics (a, b, c) and opacities [M]: when both are given, the
            exact alpha >= 1/255 culling of blocks is applied.
        block: compositing block size; 16 or a divisor of it.
        slot_budget: target pixel-Gaussian slots per chunk.
        pad_multiple: list lengths are padded to a multiple of this.
        index: [M] long, optional: the lists then hold ``index[i]`` instead of i (to
            bin a subset of a larger set of Gaussians).

    Returns:
        A :class:`TilePlan`.
    """
    if TILE_SIZE % block:
        raise ValueError(f"block size {block} must divide {TILE_SIZE}")
    device = means2d.device
    sub = TILE_SIZE // block
    tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
    bx_n, by_n = tiles_x * sub, tiles_y * sub
    m = means2d.shape[0]
    chunk_of_block = torch.full((bx_n * by_n,), -1, dtype=torch.long, device=device)
    slot_in_chunk = torch.full((bx_n * by_n,), -1, dtype=torch.long, device=device)
    plan = TilePlan(width, height, block, bx_n, by_n, m, [], chunk_of_block, slot_in_chunk)
    if m == 0:
        return plan
    with torch.no_grad():
        md = means2d.detach()
        x0, x1, y0, y1 = _block_ranges(md, radii, conics, opacities, plan, tiles_x, tiles_y)
        pairs = _sorted_pairs(x0, x1, y0, y1, depths, bx_n, index)
        if pairs is None:
            return plan
        blk_sorted, gid_sorted = pairs
        counts = torch.bincount(blk_sorted, minlength=bx_n * by_n)
        start = torch.cumsum(counts, 0) - counts
        nonempty = torch.nonzero(counts > 0).squeeze(1)
        cnt_sorted, o2 = torch.sort(counts[nonempty], descending=True, stable=True)
        blocks_sorted = nonempty[o2]
        groups = _group_blocks(cnt_sorted.tolist(), block * block, slot_budget, pad_multiple)
        for i, j, L in groups:
            _add_chunk(plan, blocks_sorted[i:j], start, counts, gid_sorted, L, md.dtype)
    return plan


def _block_ranges(md: Tensor, radii: Tensor, conics: Tensor | None,
                  opacities: Tensor | None, plan: TilePlan, tiles_x: int,
                  tiles_y: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per Gaussian, the block ranges [x0, x1) x [y0, y1): its 3-sigma tile rectangle
    (16x16 tiles, in block units), cut to the exact culling box when conics and
    opacities are given."""
    block, bx_n, by_n = plan.block, plan.blocks_x, plan.blocks_y
    sub = TILE_SIZE // block
    r = radii.to(md.dtype)
    x0 = torch.floor((md[:, 0] - r) / TILE_SIZE).clamp(0, tiles_x).long() * sub
    x1 = torch.ceil((md[:, 0] + r) / TILE_SIZE).clamp(0, tiles_x).long() * sub
    y0 = torch.floor((md[:, 1] - r) / TILE_SIZE).clamp(0, tiles_y).long() * sub
    y1 = torch.ceil((md[:, 1] + r) / TILE_SIZE).clamp(0, tiles_y).long() * sub
    if conics is not None and opacities is not None:
        # bounding box of {q <= 2 ln(255 o)}: half extents sqrt(Q Sigma_xx), ...
        cn = conics.detach()
        det = (cn[:, 0] * cn[:, 2] - cn[:, 1] * cn[:, 1]).clamp_min(1e-30)
        q = 2.0 * torch.log((opacities.detach() / _ALPHA_MIN).clamp_min(1.0))
        ex = torch.sqrt(q * cn[:, 2] / det) * 1.001 + 1e-3
        ey = torch.sqrt(q * cn[:, 0] / det) * 1.001 + 1e-3
        bx0, bx1 = _blocks_meeting(md[:, 0], ex, block, bx_n)
        by0, by1 = _blocks_meeting(md[:, 1], ey, block, by_n)
        x0, x1 = torch.maximum(x0, bx0), torch.minimum(x1, bx1)
        y0, y1 = torch.maximum(y0, by0), torch.minimum(y1, by1)
    return x0, x1, y0, y1


def _sorted_pairs(x0: Tensor, x1: Tensor, y0: Tensor, y1: Tensor, depths: Tensor,
                  bx_n: int, index: Tensor | None) -> tuple[Tensor, Tensor] | None:
    """(block, Gaussian) pairs sorted by block, front to back within a block: the
    sorted int32 block ids and the Gaussian ids (``index[i]`` when given); None when
    there are no pairs."""
    device = x0.device
    nx = (x1 - x0).clamp_min(0)
    ny = (y1 - y0).clamp_min(0)
    n = nx * ny  # blocks per Gaussian
    # pairs generated front to back, then stably sorted by block: depth order
    order = torch.argsort(depths.detach(), stable=True)
    n_o = n[order]
    total = int(n_o.sum())
    if total == 0:
        return None
    gid = torch.repeat_interleave(order, n_o)
    starts = torch.cumsum(n_o, 0) - n_o
    k = torch.arange(total, device=device) - torch.repeat_interleave(starts, n_o)
    nx_g = nx[gid]
    bx = x0[gid] + k % nx_g
    by = y0[gid] + torch.div(k, nx_g, rounding_mode="floor")
    blk = (by * bx_n + bx).to(torch.int32)  # int32 sorts faster
    blk_sorted, perm = torch.sort(blk, stable=True)
    gid_sorted = gid[perm] if index is None else index[gid[perm]]
    return blk_sorted, gid_sorted


def _group_blocks(cnt_list: list[int], ppb: int, slot_budget: int,
                  pad_multiple: int) -> list[tuple[int, int, int]]:
    """Chunks (begin, end, padded length) over blocks sorted by decreasing list length:
    similar lengths (>= 3/4 of the first), about ``slot_budget`` slots each."""
    groups: list[tuple[int, int, int]] = []
    i, nb = 0, len(cnt_list)
    while i < nb:
        L = -(-cnt_list[i] // pad_multiple) * pad_multiple
        max_b = max(1, slot_budget // (ppb * L))
        lo = min(0.75 * L, L - pad_multiple)
        j = i + 1
        while j < nb and j - i < max_b and cnt_list[j] >= lo:
            j += 1
        groups.append((i, j, L))
        i = j
    return groups


def _add_chunk(plan: TilePlan, bids: Tensor, start: Tensor, counts: Tensor,
               gid_sorted: Tensor, L: int, dtype: torch.dtype) -> None:
    """Append the chunk of blocks ``bids`` (lists padded to ``L``) to ``plan``."""
    device = bids.device
    total = gid_sorted.shape[0]
    block, bx_n = plan.block, plan.blocks_x
    ar = torch.arange(L, device=device)
    idx = start[bids][:, None] + ar
    valid = ar < counts[bids][:, None]
    ids = torch.where(valid, gid_sorted[idx.clamp_max(total - 1)], 0)
    bxs = bids % bx_n
    bys = torch.div(bids, bx_n, rounding_mode="floor")
    centers = torch.stack([bxs * block + block / 2, bys * block + block / 2],
                          dim=-1).to(dtype)
    ci = len(plan.chunks)
    plan.chunks.append(Chunk(block_x=bxs, block_y=bys, ids=ids, pad=~valid, centers=centers))
    plan.chunk_of_block[bids] = ci
    plan.slot_in_chunk[bids] = torch.arange(bids.shape[0], device=device)


def plan_subset(plan: TilePlan, pixels: Tensor) -> list[SubsetChunk | None]:
    """Distribute flat pixel indices (v * width + u) over the plan's chunks.

    Pixels in blocks without Gaussians belong to no chunk (their features are zero).

    Args:
        plan: the tile plan.
        pixels: [P] long flat pixel indices (duplicates allowed).

    Returns:
        Per chunk, a :class:`SubsetChunk`, or None when none of its pixels is requested.
    """
    device = pixels.device
    bs = plan.block
    with torch.no_grad():
        if pixels.numel() and (int(pixels.min()) < 0
                               or int(pixels.max()) >= plan.width * plan.height):
            raise ValueError("feature_pixels out of range [0, width * height)")
        u = pixels % plan.width
        v = torch.div(pixels, plan.width, rounding_mode="floor")
        blk = torch.div(v, bs, rounding_mode="floor") * plan.blocks_x + torch.div(
            u, bs, rounding_mode="floor")
        local = (v % bs) * bs + (u % bs)
        chunk = plan.chunk_of_block[blk]
        b = plan.slot_in_chunk[blk]
        keep = torch.nonzero(chunk >= 0).squeeze(1)
        chunk, b, local = chunk[keep], b[keep], local[keep]
        key = chunk * (plan.blocks_x * plan.blocks_y + 1) + b
        _, perm = torch.sort(key, stable=True)
        chunk, b, local, dest = chunk[perm], b[perm], local[perm], keep[perm]
        p_total = pixels.shape[0]
        nchunks = len(plan.chunks)
        per_chunk = torch.bincount(chunk, minlength=nchunks).tolist()
        out: list[SubsetChunk | None] = []
        begin = 0
        for ci in range(nchunks):
            cnt = per_chunk[ci]
            if cnt == 0:
                out.append(None)
                continue
            sl = slice(begin, begin + cnt)
            begin += cnt
            bb, ll, dd = b[sl], local[sl], dest[sl]
            nb = plan.chunks[ci].ids.shape[0]
            per_block = torch.bincount(bb, minlength=nb)
            s = int(per_block.max())
            first = torch.cumsum(per_block, 0) - per_block
            rank = torch.arange(cnt, device=device) - first[bb]
            rows = torch.zeros(nb, s, dtype=torch.long, device=device)
            dests = torch.full((nb, s), p_total, dtype=torch.long, device=device)
            rows[bb, rank] = bb * plan.pixels_per_block + ll
            dests[bb, rank] = dd
            out.append(SubsetChunk(rows=rows, dest=dests, valid=(dests < p_total).reshape(-1)))
    return out
