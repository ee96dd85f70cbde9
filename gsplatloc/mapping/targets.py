"""Training data: the mapping frames as tensors with their XFeat and depth targets.

XFeat dense maps (64 x H/8 x W/8) are computed once per mapping image at the feature
resolution (the resolution queries are matched at) and cached in half precision (0.6 MB
per 640x480 image; full-resolution maps are never stored). The feature loss compares
rendered features with the XFeat map upsampled (bilinear, then L2-normalised) to the
rendered pixels, at a random subset of them each step (:func:`feature_targets`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..data.scene import Frame
from ..features import DESCRIPTOR_DIM, get_extractor, image_to_tensor, sample_dense
from .config import SPARSE_DEPTH_CELL, TrainConfig


@dataclass
class TrainView:
    """One mapping frame prepared for training (tensors on the training device)."""

    name: str
    image_u8: torch.Tensor  # [H,W,3] uint8 (a quarter of the memory of float images)
    viewmat: torch.Tensor  # [4,4]
    K: torch.Tensor  # [3,3] at training resolution
    xfeat: torch.Tensor  # [64,h,w] half, XFeat map at feature resolution
    feat_size: tuple  # (W_f, H_f): the image size the XFeat map was computed at
    depth: Optional[torch.Tensor] = None  # [H,W] scene units, 0 invalid
    sparse_pix: Optional[torch.Tensor] = None  # [P] flat training-pixel indices with a point depth ...
    sparse_depth: Optional[torch.Tensor] = None  # ... [P] its depth (scene units)

    @property
    def image(self) -> torch.Tensor:
        """[H,W,3] float in [0,1]."""
        return self.image_u8.float() / 255.0


def scene_extent(frames: list[Frame]) -> float:
    """3DGS's camera extent: 1.1 x the largest distance of a camera centre from their mean."""
    C = np.stack([f.center for f in frames])
    return float(1.1 * max(np.linalg.norm(C - C.mean(0), axis=1).max(), 1e-3))


def prepare_views(frames: list[Frame], cfg: TrainConfig, desc: str = "XFeat maps", progress: bool = True,
                  with_depth: bool = False) -> list[TrainView]:
    """Load images at training resolution and compute XFeat maps at feature resolution."""
    extractor = get_extractor(cfg.device)
    views = []
    for f in tqdm(frames, desc=desc, disable=not progress, leave=False):
        ft = f.with_max_side(cfg.feature_side)
        img_f = ft.load_image()
        xfeat = extractor.dense(image_to_tensor(img_f, cfg.device))[0].half()
        tr = f.with_max_side(cfg.render_side)
        img = img_f if tr.camera == ft.camera else tr.load_image()
        depth = None
        if with_depth and f.depth_path is not None:
            depth = torch.from_numpy(tr.load_depth()).to(cfg.device)
        views.append(TrainView(
            name=f.name,
            image_u8=torch.from_numpy(np.ascontiguousarray(img)).to(cfg.device),
            viewmat=torch.tensor(tr.viewmat, dtype=torch.float32, device=cfg.device),
            K=torch.tensor(tr.camera.K, dtype=torch.float32, device=cfg.device),
            xfeat=xfeat,
            feat_size=(ft.camera.width, ft.camera.height),
            depth=depth,
        ))
    return views


def sparse_depth_targets(points: np.ndarray, view: TrainView,
                         cell: int = SPARSE_DEPTH_CELL) -> tuple[torch.Tensor, torch.Tensor]:
    """The scene points [N,3] a view sees, as (flat pixel indices [P], depths [P]) at
    training resolution: in front, inside, and within 5 % of the nearest point of their
    ``cell`` x ``cell`` pixel cell (a z-buffer: points behind the visible surface go)."""
    H, W = view.image_u8.shape[:2]
    vm = view.viewmat.double().cpu().numpy()
    K = view.K.double().cpu().numpy()
    Xc = points @ vm[:3, :3].T + vm[:3, 3]
    z = Xc[:, 2]
    front = z > 1e-6
    u = K[0, 0] * Xc[front, 0] / z[front] + K[0, 2]
    v = K[1, 1] * Xc[front, 1] / z[front] + K[1, 2]
    z = z[front]
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z = u[ok], v[ok], z[ok]
    cw = (W + cell - 1) // cell
    cid = (v // cell).astype(np.int64) * cw + (u // cell).astype(np.int64)
    zmin = np.full(cw * ((H + cell - 1) // cell), np.inf)
    np.minimum.at(zmin, cid, z)
    keep = z <= 1.05 * zmin[cid]
    pix = v[keep].astype(np.int64) * W + u[keep].astype(np.int64)
    dev = view.image_u8.device
    return torch.from_numpy(pix).to(dev), torch.from_numpy(z[keep]).float().to(dev)


def attach_sparse_depth(views: list[TrainView], points: np.ndarray, cell: int = SPARSE_DEPTH_CELL) -> None:
    """Set every view's ``sparse_pix`` / ``sparse_depth`` (:func:`sparse_depth_targets`)
    from the scene points [N,3]."""
    for v in views:
        v.sparse_pix, v.sparse_depth = sparse_depth_targets(points, v, cell)


def feature_targets(view: TrainView, pix: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """XFeat descriptors [P,64] at flat training-pixel indices ``pix`` [P] (bilinear, unit norm)."""
    u = (pix % width).float() + 0.5
    v = torch.div(pix, width, rounding_mode="floor").float() + 0.5
    Wf, Hf = view.feat_size
    pts = torch.stack([u * (Wf / width), v * (Hf / height)], dim=-1)
    return sample_dense(view.xfeat.float()[None], pts[None], Wf, Hf, mode="bilinear")[0]


@torch.no_grad()
def sample_point_features(points: torch.Tensor, views: list[TrainView], max_views: int = 24) -> torch.Tensor:
    """Initial descriptors [P,64]: mean XFeat descriptor over the views that see each point.

    A view sees a point when it projects inside the image in front of the camera (and,
    with a depth map, within 5% of the measured depth).
    """
    P = points.shape[0]
    acc = torch.zeros(P, DESCRIPTOR_DIM, device=points.device)
    step = max(1, len(views) // max_views)
    for view in views[::step]:
        Xc = points @ view.viewmat[:3, :3].T + view.viewmat[:3, 3]
        z = Xc[:, 2]
        H, W = view.image_u8.shape[:2]
        uv = Xc[:, :2] / z.clamp_min(1e-6)[:, None] * view.K.diagonal()[:2] + view.K[:2, 2]
        ok = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        if view.depth is not None:
            ui = uv[:, 0].clamp(0, W - 1).long()
            vi = uv[:, 1].clamp(0, H - 1).long()
            d = view.depth[vi, ui]
            ok &= (d > 0) & ((d - z).abs() < 0.05 * z)
        idx = ok.nonzero()[:, 0]
        if idx.numel() == 0:
            continue
        Wf, Hf = view.feat_size
        pts = uv[idx] * uv.new_tensor([Wf / W, Hf / H])
        acc[idx] += sample_dense(view.xfeat.float()[None], pts[None], Wf, Hf, mode="bilinear")[0]
    return F.normalize(acc, dim=-1)  # zero rows (unseen points) stay zero
