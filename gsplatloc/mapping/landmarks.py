"""Landmarks: the map's matchable points, for Coarse at keypoint precision.

Matching a query keypoint against every Gaussian's blended feature picks neighbours of
the right Gaussian (a Gaussian's feature is an average over the pixels it covers). A
landmark is instead a point where XFeat actually fires in the mapping images:

1. XFeat keypoints (top ``keypoints_per_view``) of every mapping image, at the map's
   feature resolution;
2. lifted to 3D with the map's own rendered depth at that view (pixels with alpha >=
   :data:`MIN_ALPHA` and no depth edge in their 3x3 neighbourhood);
3. verified in the :data:`NEIGHBOURS` mapping views closest to it: a view supports the
   landmark when the point is in front of it, its rendered depth there agrees within
   :data:`DEPTH_TOLERANCE` (not occluded) and the view's dense XFeat descriptor at the
   projection is similar (cosine >= :data:`MIN_SUPPORT_SIMILARITY`); landmarks with
   fewer than :data:`MIN_SUPPORT` supporting views are dropped (unstable detections,
   depth outliers, moving objects);
4. descriptor = the normalised mean of the keypoint's own descriptor and the dense
   descriptors of its supporting views (fused over views);
5. with ``triangulate``, re-positioned by triangulation from the keypoints matched in
   the supporting views (known poses) where that is well-posed and reprojects closely;
6. duplicates (the same point detected in several images) merged: within a voxel of
   :data:`MERGE_PX` pixel-equivalents at the scene's median depth, landmarks whose
   descriptors agree (cosine >= :data:`MERGE_SIMILARITY`) become one, positions averaged.

Stored beside the map as ``landmarks.npz`` (xyz float32 [M,3], desc float16 [M,64],
support uint8 [M], triangulated uint8 [M]: 1 where the position comes from multi-view
triangulation, 0 where from the rendered depth; absent in older files) and listed in
map.json (docs/formats.md).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..errors import MapError
from ..util import atomic_path
from ..util.config import check_config

LANDMARKS_FILE = "landmarks.npz"

#: rendered opacity a keypoint's pixel needs to be lifted with the rendered depth
MIN_ALPHA = 0.95
#: relative depth spread allowed in the 3x3 neighbourhood of a lifted keypoint
MAX_DEPTH_EDGE = 0.03
#: mapping views (the nearest ones) a landmark is verified in
NEIGHBOURS = 6
#: relative agreement of a neighbour's rendered depth with the landmark's depth
DEPTH_TOLERANCE = 0.03
#: cosine a neighbour's dense descriptor needs to support a landmark
MIN_SUPPORT_SIMILARITY = 0.75
#: supporting views a landmark needs besides the one it was detected in
MIN_SUPPORT = 1
#: merge voxel size, in pixel-equivalents at the median landmark depth
MERGE_PX = 2.0
#: cosine two landmarks of a voxel need to be merged
MERGE_SIMILARITY = 0.85
#: px at 640: radius around a projection in which a neighbour's own keypoint is an observation
MATCH_RADIUS_PX = 4.0
#: cosine such a keypoint needs to be an observation
MIN_KEYPOINT_SIMILARITY = 0.8
#: px at 640: a triangulated position is kept when every observation reprojects within this
MAX_REPROJ_PX = 2.0


@dataclass
class LandmarkConfig:
    """What the landmarks of a map are made of."""

    keypoints_per_view: int = 2048
    """XFeat keypoints detected per mapping image."""
    triangulate: bool = True
    """Triangulate landmarks seen as keypoints in two or more views (else: rendered depth only)."""

    def __post_init__(self) -> None:
        check_config(self, integers=("keypoints_per_view",), positive=("keypoints_per_view",))


def stored_descriptors(desc: torch.Tensor) -> torch.Tensor:
    """Descriptors [M,D] as ``landmarks.npz`` holds them: float16, renormalised to unit
    length in float32 (what :meth:`Landmarks.load` returns and :func:`build_landmarks`
    keeps in memory)."""
    return F.normalize(desc.half().float(), dim=-1)


@dataclass
class Landmarks:
    """xyz [M,3] world points, desc [M,D] unit descriptors, support [M] views,
    triangulated [M] bool (None: unknown, a file written before the field existed)."""

    xyz: torch.Tensor
    desc: torch.Tensor
    support: torch.Tensor
    meta: dict = dataclasses.field(default_factory=dict)
    triangulated: Optional[torch.Tensor] = None

    def precise(self) -> torch.Tensor:
        """[M] bool: landmarks whose position was triangulated (all, when unknown)."""
        if self.triangulated is None:
            return torch.ones(len(self), dtype=torch.bool, device=self.xyz.device)
        return self.triangulated.bool()

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def to(self, device) -> "Landmarks":
        tri = self.triangulated.to(device) if self.triangulated is not None else None
        return Landmarks(self.xyz.to(device), self.desc.to(device), self.support.to(device), dict(self.meta), tri)

    def save(self, folder: Union[str, Path]) -> Path:
        path = Path(folder) / LANDMARKS_FILE
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                extra = {} if self.triangulated is None else {
                    "triangulated": self.triangulated.cpu().to(torch.uint8).numpy()}
                np.savez_compressed(fh, xyz=self.xyz.cpu().float().numpy(),
                                    desc=self.desc.cpu().half().numpy(),
                                    support=self.support.cpu().clamp(0, 255).to(torch.uint8).numpy(), **extra)
        return path

    @staticmethod
    def load(folder: Union[str, Path], device="cpu") -> Optional["Landmarks"]:
        """The landmarks of a map folder, or None when it has none (older maps)."""
        path = Path(folder) / LANDMARKS_FILE
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                xyz, desc, sup = z["xyz"], z["desc"], z["support"]
                tri = z["triangulated"] if "triangulated" in z.files else None
        except Exception as e:  # truncated / corrupt archive
            raise MapError(f"{path}: corrupt landmarks file ({str(e).splitlines()[0][:120]})") from None
        if xyz.ndim != 2 or xyz.shape[1] != 3 or desc.shape[0] != xyz.shape[0] or sup.shape[0] != xyz.shape[0] \
                or (tri is not None and tri.shape != (xyz.shape[0],)):
            raise MapError(f"{path}: inconsistent landmark arrays {xyz.shape}, {desc.shape}, {sup.shape}"
                           + ("" if tri is None else f", {tri.shape}"))
        return Landmarks(torch.from_numpy(xyz).to(device), stored_descriptors(torch.from_numpy(desc)).to(device),
                         torch.from_numpy(sup.astype(np.int64)).to(device),
                         triangulated=None if tri is None else torch.from_numpy(tri.astype(bool)).to(device))


@dataclass
class _View:
    K: torch.Tensor  # [3,3] at the feature resolution
    R: torch.Tensor  # [3,3]
    t: torch.Tensor  # [3]
    width: int
    height: int
    depth: torch.Tensor  # [H,W] rendered
    dense: torch.Tensor  # [1,64,h,w] unit XFeat descriptors
    center: torch.Tensor  # [3]
    kp_uv: torch.Tensor  # [P,2] all XFeat keypoints of the view
    kp_desc: torch.Tensor  # [P,D]


def build_landmarks(gmap, frames: Sequence, extractor, feature_side: int, config: Optional[LandmarkConfig] = None,
                    progress: bool = True) -> Landmarks:
    """Landmarks of ``gmap`` from the mapping ``frames`` (images resized to ``feature_side``)."""
    cfg = config or LandmarkConfig()
    t0 = time.time()
    views, xyz, desc, owner, uv = [], [], [], [], []
    for i, fr in enumerate(tqdm(frames, desc="landmarks", disable=not progress, dynamic_ncols=True)):
        view, kp_xyz, kp_desc, kp_uv = _detect_and_lift(gmap, fr, extractor, feature_side, cfg)
        views.append(view)
        xyz.append(kp_xyz)
        desc.append(kp_desc)
        uv.append(kp_uv)
        owner.append(torch.full((len(kp_xyz),), i, dtype=torch.long))
    xyz, desc, owner, uv = torch.cat(xyz), torch.cat(desc), torch.cat(owner), torch.cat(uv)
    n_detected = len(xyz)
    support, fused, obs = _verify(views, xyz, desc, owner, cfg)
    tri = torch.zeros(len(xyz), dtype=torch.bool)
    if cfg.triangulate:
        xyz, tri = _triangulate(views, xyz, owner, uv, obs)
    keep = support >= MIN_SUPPORT
    xyz, fused, support, tri = xyz[keep], fused[keep], support[keep], tri[keep]
    xyz, fused, support, tri = _merge(xyz, fused, support, tri, views)
    meta = {"detected": n_detected, "verified": int(keep.sum()), "triangulated": int(tri.sum()), "landmarks": len(xyz),
            "views": len(frames), "time_s": round(time.time() - t0, 1), "config": dataclasses.asdict(cfg)}
    # at the precision landmarks.npz stores: a map localizes the same in memory, right
    # after build_map, as saved and reloaded
    return Landmarks(xyz, stored_descriptors(fused), support, meta, tri)


def _detect_and_lift(gmap, frame, extractor, feature_side: int, cfg: LandmarkConfig):
    """One mapping view: its render (depth) and dense XFeat map, and its keypoints
    lifted to world points [P,3] with their descriptors [P,D] (valid depth only)."""
    from ..features import image_to_tensor

    fr = frame.with_max_side(feature_side)
    dev = gmap.means.device
    img = image_to_tensor(fr.load_image(), dev)
    K = torch.as_tensor(fr.camera.K, dtype=torch.float32, device=dev)
    R = torch.as_tensor(fr.R, dtype=torch.float32, device=dev)
    t = torch.as_tensor(fr.t, dtype=torch.float32, device=dev)
    vm = torch.eye(4, device=dev)
    vm[:3, :3], vm[:3, 3] = R, t
    W, H = fr.camera.width, fr.camera.height
    with torch.no_grad():
        out = gmap.render(vm, K, W, H)
        dense, kp = extractor.extract(img, cfg.keypoints_per_view)
    depth = torch.where(out.alpha >= MIN_ALPHA, out.depth, torch.zeros_like(out.depth))
    view = _View(K, R, t, W, H, depth, F.normalize(dense, dim=1), -(R.T @ t), kp.keypoints, kp.descriptors)
    uv = kp.keypoints
    ui = uv[:, 0].long().clamp(0, W - 1)
    vi = uv[:, 1].long().clamp(0, H - 1)
    d = depth[vi, ui]
    # no depth edge: the 3x3 neighbourhood's depths within MAX_DEPTH_EDGE of each other
    dp = F.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")
    lo = -F.max_pool2d(-dp, 3, stride=1)[0, 0]
    hi = F.max_pool2d(dp, 3, stride=1)[0, 0]
    ok = (d > 0) & (lo[vi, ui] > 0) & ((hi[vi, ui] - lo[vi, ui]) <= MAX_DEPTH_EDGE * d)
    uv, d = uv[ok], d[ok]
    Xc = torch.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * d, (uv[:, 1] - K[1, 2]) / K[1, 1] * d, d], -1)
    Xw = (Xc - t) @ R  # R^T (Xc - t)
    return view, Xw, kp.descriptors[ok], uv


def _neighbour_views(views: list[_View], k: int) -> torch.Tensor:
    """[V,k] indices of each view's k nearest other views (camera centres and viewing
    directions both count: distance + 0.5 x scene size x (1 - cos angle))."""
    C = torch.stack([v.center for v in views])
    Z = torch.stack([v.R[2] for v in views])  # optical axes in world
    dist = torch.cdist(C, C)
    size = float(dist.max()) if len(views) > 1 else 1.0
    cost = dist + 0.5 * size * (1 - Z @ Z.T)
    cost.fill_diagonal_(float("inf"))
    k = min(k, len(views) - 1)
    return cost.topk(k, largest=False).indices if k > 0 else torch.zeros(len(views), 0, dtype=torch.long)


def _verify(views: list[_View], xyz: torch.Tensor, desc: torch.Tensor, owner: torch.Tensor,
            cfg: LandmarkConfig) -> tuple[torch.Tensor, torch.Tensor, list]:
    """Supporting views [M] of every landmark, its fused descriptor [M,D], and the
    keypoint observations [(landmark idx [Q], view j, keypoint uv [Q,2])] in them."""
    from ..features import sample_dense

    nbrs = _neighbour_views(views, NEIGHBOURS)
    support = torch.zeros(len(xyz), dtype=torch.long, device=xyz.device)
    acc = desc.clone().float()
    obs = []
    for j, v in enumerate(views):
        cand = (nbrs[owner] == j).any(1).nonzero()[:, 0]  # landmarks whose owner has j as a neighbour
        if cand.numel() == 0:
            continue
        Xc = xyz[cand] @ v.R.T + v.t
        z = Xc[:, 2]
        u = v.K[0, 0] * Xc[:, 0] / z.clamp_min(1e-6) + v.K[0, 2]
        w = v.K[1, 1] * Xc[:, 1] / z.clamp_min(1e-6) + v.K[1, 2]
        inside = (z > 0) & (u >= 0) & (u < v.width) & (w >= 0) & (w < v.height)
        ui, wi = u.long().clamp(0, v.width - 1), w.long().clamp(0, v.height - 1)
        dr = v.depth[wi, ui]
        visible = inside & (dr > 0) & ((dr - z).abs() <= DEPTH_TOLERANCE * z)
        if not visible.any():
            continue
        idx = cand[visible]
        uv = torch.stack([u[visible], w[visible]], -1)
        dj = sample_dense(v.dense, uv[None], v.width, v.height)[0].float()  # [P,D] unit
        good = (dj * desc[idx].float()).sum(-1) >= MIN_SUPPORT_SIMILARITY
        support[idx[good]] += 1
        acc.index_add_(0, idx[good], dj[good])
        if cfg.triangulate and good.any():
            obs.append(_keypoint_observations(v, j, idx[good], uv[good], desc[idx[good]]))
    return support, F.normalize(acc, dim=-1), obs


def _keypoint_observations(v: _View, j: int, idx: torch.Tensor, uv: torch.Tensor, desc: torch.Tensor):
    """(landmark idx [Q], j, keypoint uv [Q,2]): for each projection uv [P,2], view j's own
    keypoint within :data:`MATCH_RADIUS_PX` with the most similar descriptor (>= the floor)."""
    r = MATCH_RADIUS_PX * max(v.width, v.height) / 640.0
    dist = torch.cdist(uv.float(), v.kp_uv.float())  # [P,K]
    sim = desc.float() @ v.kp_desc.float().T
    sim = torch.where(dist <= r, sim, torch.full_like(sim, -2.0))
    best, arg = sim.max(1) if sim.shape[1] else (torch.full((len(uv),), -2.0), torch.zeros(len(uv), dtype=torch.long))
    ok = best >= MIN_KEYPOINT_SIMILARITY
    return idx[ok], j, v.kp_uv[arg[ok]]


def _triangulate(views: list[_View], xyz: torch.Tensor, owner: torch.Tensor, uv: torch.Tensor,
                 obs: list) -> tuple[torch.Tensor, torch.Tensor]:
    """Landmarks [M,3] re-positioned by linear triangulation from their own keypoint and
    the keypoint observations in other views (known poses), where the solution is
    well-posed and reprojects within :data:`MAX_REPROJ_PX` everywhere; and which [M] bool."""
    M = len(xyz)
    A = torch.zeros(M, 3, 3, dtype=torch.float64)
    b = torch.zeros(M, 3, dtype=torch.float64)
    count = torch.zeros(M, dtype=torch.long)
    rows = [(torch.arange(M), owner, uv)] + [(i, torch.full_like(i, j), u) for i, j, u in obs]
    Ks = torch.stack([v.K for v in views]).double()
    Rs = torch.stack([v.R for v in views]).double()
    ts = torch.stack([v.t for v in views]).double()
    for i, j, u in rows:
        # ray direction d = R^T K^-1 [u,v,1] through the centre c: (I - d d^T)(X - c) = 0
        K, R, t = Ks[j], Rs[j], ts[j]
        xn = torch.stack([(u[:, 0].double() - K[:, 0, 2]) / K[:, 0, 0], (u[:, 1].double() - K[:, 1, 2]) / K[:, 1, 1],
                          torch.ones(len(u), dtype=torch.float64)], -1)
        d = F.normalize((R.transpose(1, 2) @ xn[:, :, None])[:, :, 0], dim=-1)
        c = -(R.transpose(1, 2) @ t[:, :, None])[:, :, 0]
        P = torch.eye(3, dtype=torch.float64) - d[:, :, None] * d[:, None, :]
        A.index_add_(0, i, P)
        b.index_add_(0, i, (P @ c[:, :, None])[:, :, 0])
        count.index_add_(0, i, torch.ones_like(i))
    cand = count >= 2
    eig = torch.linalg.eigvalsh(A[cand])
    cand_idx = cand.nonzero()[:, 0]
    well = eig[:, 0] > 1e-4 * count[cand].double()  # rays not (nearly) parallel: > ~0.6 deg apart
    cand_idx = cand_idx[well]
    X = torch.linalg.solve(A[cand_idx], b[cand_idx])
    worst = torch.zeros(len(cand_idx), dtype=torch.float64)
    pos = torch.full((M,), -1, dtype=torch.long)
    pos[cand_idx] = torch.arange(len(cand_idx))
    for i, j, u in rows:
        sel = pos[i] >= 0
        if not sel.any():
            continue
        k = pos[i][sel]
        Xc = (Rs[j[sel]] @ X[k][:, :, None])[:, :, 0] + ts[j[sel]]
        Kj = Ks[j[sel]]
        pu = Kj[:, 0, 0] * Xc[:, 0] / Xc[:, 2].clamp_min(1e-9) + Kj[:, 0, 2]
        pv = Kj[:, 1, 1] * Xc[:, 1] / Xc[:, 2].clamp_min(1e-9) + Kj[:, 1, 2]
        err = torch.hypot(pu - u[sel, 0].double(), pv - u[sel, 1].double())
        err = torch.where(Xc[:, 2] > 0, err, torch.full_like(err, float("inf")))
        scale = 640.0 / max(views[0].width, views[0].height)
        worst = worst.scatter_reduce_(0, k, err * scale, reduce="amax")
    ok = worst <= MAX_REPROJ_PX
    out = xyz.clone()
    out[cand_idx[ok]] = X[ok].to(xyz.dtype)
    tri = torch.zeros(M, dtype=torch.bool)
    tri[cand_idx[ok]] = True
    return out, tri


def _merge(xyz: torch.Tensor, desc: torch.Tensor, support: torch.Tensor, tri: torch.Tensor,
           views: list[_View]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One landmark per voxel and descriptor cluster: in each voxel (:data:`MERGE_PX` pixel
    equivalents at the median landmark depth) the best-supported landmark absorbs the
    others whose descriptors agree; the rest stay as they are. A merged landmark is
    triangulated [M] when all its members were."""
    if len(xyz) == 0:
        return xyz, desc, support, tri
    C = torch.stack([v.center for v in views])
    depth = float(torch.cdist(xyz, C).min(1).values.median())  # typical viewing distance
    size = MERGE_PX * depth / float(views[0].K[0, 0])
    cell = torch.floor(xyz / max(size, 1e-9)).long()
    _, vox = torch.unique(cell, dim=0, return_inverse=True)
    order = torch.argsort(vox * (int(support.max()) + 1) - support)  # by voxel, best support first
    vox_o = vox[order]
    first = torch.ones_like(vox_o, dtype=torch.bool)
    first[1:] = vox_o[1:] != vox_o[:-1]
    rep_of_pos = torch.cummax(torch.where(first, torch.arange(len(order)), torch.zeros_like(order)), 0).values
    rep = order[rep_of_pos]  # the representative of each landmark's voxel
    absorb = (desc[order] * desc[rep]).sum(-1) >= MERGE_SIMILARITY
    absorb &= ~first
    target = torch.where(absorb, rep, order)  # absorbed ones go to their representative
    M = len(xyz)
    cnt = torch.zeros(M, device=xyz.device).index_add_(0, target, torch.ones(M, device=xyz.device))
    xs = torch.zeros_like(xyz).index_add_(0, target, xyz[order])
    ds = torch.zeros_like(desc).index_add_(0, target, desc[order])
    sp = torch.zeros_like(support).index_add_(0, target, support[order])
    tr = torch.zeros(M, device=xyz.device).index_add_(0, target, tri[order].float())
    keep = cnt > 0
    return xs[keep] / cnt[keep, None], F.normalize(ds[keep], dim=-1), sp[keep], tr[keep] >= cnt[keep]
