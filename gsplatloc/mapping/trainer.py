"""Feature-3DGS training: Gaussians with colour and XFeat descriptors from posed images.

Loss (docs/architecture.md): (1-l) L1(rgb') + l (1 - SSIM(rgb')) + w_f L1(F, F_xfeat), l = 0.2,
w_f = 1, + w_s (relative error of the depth at the scene's 3D points), optionally + w_d
L1(depth) where a sensor depth is valid and + w_o mean(opacity), + w_a mean(max(0, a_t -
alpha)) (the opacity term: opaque surfaces, a_t = 1 by default); rgb' is the render through
the view's learned gain and bias (the exposure model, ``TrainConfig.exposure``), or the
render itself.

Feature targets. XFeat dense maps (64 x H/8 x W/8) are computed once per mapping image at
``feature_max_side`` (the resolution queries are matched at) and cached in half precision
(0.6 MB per 640x480 image, so 1000 images fit in ~0.6 GB; full-resolution maps are never
stored). Two feature losses are implemented:

* ``"subset"`` (default): the paper's full-resolution objective -- the XFeat map upsampled
  (bilinear, then L2-normalised) to the rendered pixels -- evaluated on a random subset of
  ``feature_fraction`` of the pixels each step, an unbiased estimate of the full loss at a
  fraction of the cost (features are composited only at those pixels).
* ``"downsample"``: the released code's objective -- the full rendered feature map
  area-downsampled to the XFeat grid and compared cell by cell.

Optimisation follows 3DGS: per-parameter Adam learning rates, exponential decay of the
position learning rate (scaled by the scene extent), SH degree raised over time, and
densification through :class:`DensifyStrategy`. Training is seedable, shows a tqdm bar,
checkpoints periodically to ``OUT/checkpoint.pt`` and resumes from it.
"""
from __future__ import annotations

import dataclasses
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..errors import GsplatlocError, MapError
from ..features import DESCRIPTOR_DIM, get_extractor, image_to_tensor, sample_dense
from ..data.scene import Frame, Scene
from .gaussians import GaussianMap
from .losses import psnr_and_aligned, ssim as fused_ssim
from .strategy import DensifyConfig, DensifyStrategy
from ..util import atomic_path, resolve_device
from ..util.config import ConfigError, check_config
from ..util.device import check_device_name
from ..util.constants import REFERENCE_SIDE_PX

CHECKPOINT = "checkpoint.pt"


@dataclass
class TrainConfig:
    """Mapping settings. Defaults are the CPU settings (minutes for ~50 images)."""

    iterations: int = 2000
    # training render resolution (longer image side). 640 px, the queries' resolution, since
    # the compiled CPU rasterizer: builds of 409-557 s on the dev scenes (320 px: 149-199 s),
    # query-view PSNR at 640 px +0.1 / +2.2 / +1.4 dB (tum / strecha / ngp_fox), Base 2.38 ->
    # 1.74, 7.19 -> 1.29, 0.207 -> 0.181 cm, Fine 0.90 -> 1.07, 1.73 -> 1.83, 0.221 -> 0.177 cm
    max_side: int = 640
    feature_max_side: int = REFERENCE_SIDE_PX  # XFeat targets are computed at this resolution
    sh_degree: int = 3
    sh_increase_every: int = 400
    lambda_dssim: float = 0.2
    feature_weight: float = 1.0
    feature_loss: Literal["subset", "downsample"] = "subset"
    feature_fraction: float = 1.0 / 16
    feature_init: Literal["sample", "zero"] = "sample"  # sample: XFeat of the frames seeing each point
    depth_weight: float = 0.0
    # sparse depth supervision from the scene's 3D points (SfM / triangulated): each
    # mapping view's nearest points (per sparse_depth_cell px cell) give the rendered
    # depth a target; L1 on the relative error, this weight (0 = off). Measured with the
    # CPU defaults (rendered depth error at the query views, 0 -> 0.2): ngp_fox 16.3% ->
    # 1.0% (Fine 0.47 -> 0.28 cm), tum_fr3_cabinet 8.2% -> 2.2% (Fine 1.98 -> 1.54 cm),
    # strecha_entry-P10 0.9% -> 0.27% (Fine 0.93 -> 2.09 cm, 3 queries); PSNR unchanged.
    # 0.2 -> 0.5 (README "What changed"; two seeds per scene, Fine per query against the
    # same seed's 0.2 build): tum x0.77 / x0.93 (medians 0.93 -> 0.67, 1.01 -> 0.76 cm),
    # ngp_fox x0.98 / x0.88, strecha x0.83 / x1.11 (3 queries); ngp_fox PSNR -0.5 dB, its
    # Coarse x1.05 / x1.18; the room (`make demo`) Fine 0.45 -> 0.40 cm; the test map's Coarse
    # on its landmarks 3.8-9.0 -> 1.6-2.2 cm over seeds 0-5
    sparse_depth_weight: float = 0.5
    sparse_depth_cell: int = 4
    # L1 on the Gaussians' opacities (mean over the map), as 3DGS-MCMC: fewer half-transparent
    # layers per pixel (0 = off). Measured at 0.01 with the CPU defaults (README "What
    # changed"): tum_fr3_cabinet builds in 561 s instead of 730 (65-69k Gaussians) and Fine 1.05
    # -> 0.87 cm (seed 1: 0.97 -> 1.05), strecha / ngp_fox Fine 1.45 -> 1.60 / 0.196 -> 0.168 cm; but the generated
    # room's surfaces lose their opacity (landmarks 6394 -> 2212, Coarse 2.8 -> 13.6 cm, 2
    # queries lost; 0.002: Fine 0.54 -> 0.84 cm), so it stays off by default; with the
    # opacity term below on, 0.01 is no better on the room or TUM (Fine 0.59, 1.24 cm)
    opacity_reg: float = 0.0
    # L1 of (1 - rendered alpha) over the training frame: every mapping pixel sees some
    # surface, so the map is pulled to opaque surfaces instead of stacks of half-transparent
    # layers (where colour x opacity is all RGB sees, a black background makes the two
    # equivalent). Measured with the CPU defaults, 0 -> 0.1 (README "What changed"): the
    # generated room's held-out pixels behind alpha >= 0.95 21% -> 96%, `gsplatloc demo`
    # Coarse 2.83 -> 0.84, Base 0.56 -> 0.45, Fine 0.54 -> 0.49 cm; on the dev scenes
    # (already ~95% opaque; 55 queries of five paired builds) Coarse per query x0.89, Fine
    # x1.07, Base x1.14 (TUM's Base x1.25 on two seeds); 0.01: room Fine 0.46, Coarse 1.61
    # cm, dev scenes (one seed each) Fine x1.08
    opaque_weight: float = 0.1
    # the term acts on pixels whose alpha is below this (1 = every pixel short of opaque).
    # 0.95 on the room (demo settings): Coarse 0.86, Base 0.46, Fine 0.51 cm (opaque share
    # 82 %), nearly the L1's gains while it leaves the dev scenes' ~95 % opaque pixels alone;
    # but on the six dev-scene builds (three scenes x seeds 0, 1) against 1.0, medians
    # Coarse x1.15, Base x0.95, Fine x1.09 (rotation x1.11): 1.0 stays the default
    opaque_threshold: float = 1.0
    # flat Gaussians: this weight times the mean ratio of each Gaussian's smallest scale to
    # its largest, the largest held fixed in the gradient (discs on the surface rather than
    # blobs around it; 0 = off)
    flat_weight: float = 0.0
    init_opacity: float = 0.1
    max_init_points: int = 100_000
    max_gaussians: int = 80_000  # CPU budget; the CUDA defaults allow 1M
    lr_means: float = 1.6e-4  # x scene extent
    lr_means_final: float = 1.6e-6
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3
    lr_features: float = 5e-3
    densify: Optional[DensifyConfig] = None  # None: DensifyConfig.for_iterations(iterations)
    seed: int = 0
    device: str = "auto"
    checkpoint_every: int = 500
    evaluate: bool = True
    # landmarks for Coarse (mapping/landmarks.py): XFeat keypoints of the mapping images
    # lifted with the map's depth, verified and fused over views
    landmarks: bool = True
    # per-view colour gain and bias (log-gain and bias per channel: 6 numbers per mapping
    # image) learned with the map and held at zero mean over the views, so that exposure
    # and white balance that differ between the mapping images (auto-exposure cameras) are
    # explained by them instead of being baked into the Gaussians' colours
    exposure: bool = True
    lr_exposure: float = 2e-2

    def __post_init__(self) -> None:
        check_config(self, integers=("iterations", "max_side", "feature_max_side", "sh_degree", "sh_increase_every",
                                     "max_init_points", "max_gaussians", "seed", "checkpoint_every",
                                     "sparse_depth_cell"),
                     positive=("iterations", "max_side", "feature_max_side", "sh_increase_every", "max_init_points",
                               "max_gaussians", "lr_means", "lr_quats", "lr_scales", "lr_opacity", "lr_sh",
                               "lr_features", "feature_fraction", "lr_exposure"),
                     nonnegative=("feature_weight", "depth_weight", "lr_means_final", "checkpoint_every",
                                  "sparse_depth_weight", "opacity_reg", "opaque_weight", "flat_weight"),
                     unit=("lambda_dssim", "feature_fraction", "init_opacity", "opaque_threshold"))
        if not 0 <= self.sh_degree <= 3:
            raise ConfigError(f"TrainConfig.sh_degree = {self.sh_degree}: must be 0..3")
        check_device_name(self.device)

    def resolved(self) -> "TrainConfig":
        dens = self.densify or DensifyConfig.for_iterations(self.iterations, self.max_gaussians)
        return dataclasses.replace(self, densify=dens, device=resolve_device(self.device))

    def to_dict(self) -> dict:
        d = asdict(self)
        return d


def cpu_or_gpu_defaults(device: str = "auto") -> TrainConfig:
    """CPU defaults (2000 steps, 640 px renders, at most 80k Gaussians), or on CUDA the
    paper's 15k steps with up to 1M Gaussians."""
    dev = resolve_device(device)
    if dev.startswith("cuda"):
        return TrainConfig(iterations=15_000, max_side=640, feature_max_side=640, max_gaussians=1_000_000,
                           device=dev)
    return TrainConfig(device=dev)


def scene_extent(frames: list[Frame]) -> float:
    """3DGS's camera extent: 1.1 x the largest distance of a camera centre from their mean."""
    C = np.stack([f.center for f in frames])
    return float(1.1 * max(np.linalg.norm(C - C.mean(0), axis=1).max(), 1e-3))


# ---------------------------------------------------------------------- data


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


def prepare_views(frames: list[Frame], cfg: TrainConfig, desc: str = "XFeat maps", progress: bool = True,
                  with_depth: bool = False) -> list[TrainView]:
    """Load images at training resolution and compute XFeat maps at feature resolution."""
    extractor = get_extractor(cfg.device)
    views = []
    for f in tqdm(frames, desc=desc, disable=not progress, leave=False):
        ft = f.with_max_side(cfg.feature_max_side)
        img_f = ft.load_image()
        xfeat = extractor.dense(image_to_tensor(img_f, cfg.device))[0].half()
        tr = f.with_max_side(cfg.max_side)
        img = img_f if tr.camera == ft.camera else tr.load_image()
        depth = None
        if with_depth and f.depth_path is not None:
            d = tr.load_depth()
            depth = torch.from_numpy(d).to(cfg.device)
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


def sparse_depth_targets(points: np.ndarray, view: TrainView, cell: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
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


def attach_sparse_depth(views: list[TrainView], points: np.ndarray, cell: int = 4) -> None:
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


# ---------------------------------------------------------------------- trainer


class Trainer:
    """Optimises a :class:`GaussianMap` on prepared views; see the module docstring."""

    def __init__(self, gmap: GaussianMap, views: list[TrainView], cfg: TrainConfig, extent: float):
        self.cfg = cfg
        self.views = views
        self.extent = extent
        self.device = cfg.device
        self.params = {k: torch.nn.Parameter(v.detach().to(self.device).contiguous())
                       for k, v in gmap.tensors().items()}
        lrs = {"means": cfg.lr_means * extent, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
               "opacity_logits": cfg.lr_opacity, "sh": cfg.lr_sh, "features": cfg.lr_features}
        self.optimizer = _adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in self.params.items()])
        self.step = 0
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.strategy = DensifyStrategy(cfg.densify, extent, generator=self.generator)
        self.order: list[int] = []
        self.meta = dict(gmap.meta)
        self.log: list[dict] = []
        # per view [2,3]: log-gain and bias per channel (cfg.exposure); separate parameters so
        # that Adam moves only the view of the step
        self.exposure = [torch.nn.Parameter(torch.zeros(2, 3, device=self.device)) for _ in views] \
            if cfg.exposure else []
        self.exposure_optimizer = torch.optim.Adam(self.exposure, lr=cfg.lr_exposure) if self.exposure else None

    # ------------------------------------------------------------------ schedule
    def _lr_means(self, step: int) -> float:
        t = min(step / max(self.cfg.iterations, 1), 1.0)
        lr0, lr1 = self.cfg.lr_means * self.extent, self.cfg.lr_means_final * self.extent
        return math.exp(math.log(lr0) * (1 - t) + math.log(lr1) * t)

    def _active_sh(self, step: int) -> int:
        return min(self.cfg.sh_degree, step // max(self.cfg.sh_increase_every, 1))

    def _next_view(self) -> int:
        """Index of the next view: every view once per epoch, in a seeded random order."""
        if not self.order:
            self.order = torch.randperm(len(self.views), generator=self.generator).tolist()
        return self.order.pop()

    def apply_exposure(self, rgb: torch.Tensor, index: int) -> torch.Tensor:
        """``rgb`` [H,W,3] rendered for view ``index`` with that view's learned gain and
        bias (unchanged when the exposure model is off)."""
        if not self.exposure:
            return rgb
        e = self.exposure[index]
        return rgb * e[0].exp() + e[1]

    def exposure_table(self) -> np.ndarray:
        """[V,2,3] the learned per-view log-gains and biases (zeros when off)."""
        if not self.exposure:
            return np.zeros((len(self.views), 2, 3))
        return torch.stack([e.detach() for e in self.exposure]).cpu().double().numpy()

    # ------------------------------------------------------------------ one step
    def render(self, view: TrainView, feature_pixels=None, features: bool = True, sh_degree: Optional[int] = None):
        from ..render import rasterize

        p = self.params
        deg = self._active_sh(self.step) if sh_degree is None else sh_degree
        H, W = view.image_u8.shape[:2]
        return rasterize(
            p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["opacity_logits"]),
            p["sh"][:, : (deg + 1) ** 2], view.viewmat, view.K, W, H,
            features=p["features"] if features else None, sh_degree=deg, feature_pixels=feature_pixels,
        )

    def train_step(self) -> dict:
        cfg = self.cfg
        index = self._next_view()
        view = self.views[index]
        H, W = view.image_u8.shape[:2]
        for g in self.optimizer.param_groups:
            if g["name"] == "means":
                g["lr"] = self._lr_means(self.step)
        pix = None
        if cfg.feature_weight > 0 and cfg.feature_loss == "subset":
            n = max(64, int(H * W * cfg.feature_fraction))
            pix = torch.randint(0, H * W, (n,), generator=self.generator).to(self.device)
        out = self.render(view, feature_pixels=pix, features=cfg.feature_weight > 0)
        self.strategy.step_pre_backward(out)
        rgb = self.apply_exposure(out.rgb, index)
        gt = view.image
        l1 = (rgb - gt).abs().mean()
        ssim = fused_ssim(rgb, gt)
        loss = (1 - cfg.lambda_dssim) * l1 + cfg.lambda_dssim * (1 - ssim)
        floss = torch.zeros((), device=self.device)
        if cfg.feature_weight > 0:
            if cfg.feature_loss == "subset":
                target = feature_targets(view, pix, W, H)
                floss = (out.features - target).abs().mean()
            else:  # "downsample"
                h, w = view.xfeat.shape[-2:]
                pred = F.adaptive_avg_pool2d(out.features.permute(2, 0, 1)[None], (h, w))[0]
                floss = (pred - view.xfeat.float()).abs().mean()
            loss = loss + cfg.feature_weight * floss
        if cfg.sparse_depth_weight > 0 and view.sparse_pix is not None and len(view.sparse_pix):
            d = out.depth.reshape(-1)[view.sparse_pix]
            a = out.alpha.detach().reshape(-1)[view.sparse_pix] > 0.5
            if a.any():
                rel = (d[a] - view.sparse_depth[a]).abs() / view.sparse_depth[a]
                loss = loss + cfg.sparse_depth_weight * rel.mean()
        if cfg.opacity_reg > 0:
            loss = loss + cfg.opacity_reg * torch.sigmoid(self.params["opacity_logits"]).mean()
        if cfg.opaque_weight > 0:
            loss = loss + cfg.opaque_weight * (cfg.opaque_threshold - out.alpha).clamp_min(0).mean()
        if cfg.flat_weight > 0:
            ls = self.params["log_scales"]
            # the largest scale detached: the term shrinks the smallest axis, it never grows a disc
            loss = loss + cfg.flat_weight * (ls.min(dim=1).values - ls.max(dim=1).values.detach()).exp().mean()
        if cfg.depth_weight > 0 and view.depth is not None:
            valid = (view.depth > 0) & (out.alpha.detach() > 0.5)
            if valid.any():
                loss = loss + cfg.depth_weight * (out.depth[valid] - view.depth[valid]).abs().mean()
        self.optimizer.zero_grad(set_to_none=True)
        if self.exposure_optimizer is not None:
            self.exposure_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        msg = self.strategy.step_post_backward(self.params, self.optimizer, out, self.step, W, H)
        self.optimizer.step()
        if self.exposure_optimizer is not None:
            self.exposure_optimizer.step()
            with torch.no_grad():  # zero mean over the views: the map keeps the mean exposure
                mean = torch.stack(self.exposure).mean(0)
                for e in self.exposure:
                    e -= mean
        self.step += 1
        return {"loss": loss.item(), "l1": l1.item(), "feat": floss.item(), "n": self.num_gaussians, "msg": msg}

    @property
    def num_gaussians(self) -> int:
        return int(self.params["means"].shape[0])

    def gaussian_map(self) -> GaussianMap:
        return GaussianMap(**{k: v.detach().clone() for k, v in self.params.items()}, meta=dict(self.meta))

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "params": {k: v.detach().cpu() for k, v in self.params.items()},
            "optimizer": self.optimizer.state_dict(),
            "strategy": {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in self.strategy.state_dict().items()},
            "generator": self.generator.get_state(),
            "order": list(self.order),
            "config": _config_key(self.cfg),
            "log": self.log,
            "exposure": [e.detach().cpu() for e in self.exposure],
            "exposure_optimizer": self.exposure_optimizer.state_dict() if self.exposure_optimizer else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = int(state["step"])
        self.params = {k: torch.nn.Parameter(v.to(self.device)) for k, v in state["params"].items()}
        lrs = {g["name"]: g["lr"] for g in self.optimizer.param_groups}
        self.optimizer = _adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in self.params.items()])
        self.optimizer.load_state_dict(state["optimizer"])
        self.strategy.load_state_dict({k: (v.to(self.device) if torch.is_tensor(v) else v)
                                       for k, v in state["strategy"].items()})
        self.generator.set_state(state["generator"])
        self.order = list(state["order"])
        self.log = list(state.get("log", []))
        if self.exposure:
            self.exposure = [torch.nn.Parameter(e.to(self.device)) for e in state["exposure"]]
            self.exposure_optimizer = torch.optim.Adam(self.exposure, lr=self.cfg.lr_exposure)
            self.exposure_optimizer.load_state_dict(state["exposure_optimizer"])

    def save_checkpoint(self, path: Path) -> None:
        with atomic_path(path) as tmp:
            torch.save(self.state_dict(), tmp)


def _adam(groups: list) -> torch.optim.Optimizer:
    """Adam with 3DGS's eps; the fused kernel (5x faster on CPU here) where available."""
    try:
        return torch.optim.Adam(groups, eps=1e-15, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(groups, eps=1e-15)


def _config_key(cfg: TrainConfig) -> dict:
    """The settings a checkpoint must agree on to be resumed (everything but bookkeeping)."""
    d = cfg.to_dict()
    for k in ("checkpoint_every", "evaluate", "device"):
        d.pop(k, None)
    return d


# ---------------------------------------------------------------------- evaluation


@torch.no_grad()
def evaluate_views(trainer: Trainer, views: list[TrainView], grid_step: int = 4) -> dict:
    """Mean PSNR (rgb), mean PSNR after a per-channel gain and bias fit of each render to
    its image (``psnr_aligned``: the map's photometry with the view's exposure factored
    out), and mean cosine similarity of rendered vs. XFeat features on ``views``."""
    psnrs, aligned, coss = [], [], []
    for view in views:
        H, W = view.image_u8.shape[:2]
        ys, xs = torch.meshgrid(torch.arange(grid_step // 2, H, grid_step), torch.arange(grid_step // 2, W, grid_step),
                                indexing="ij")
        pix = (ys * W + xs).reshape(-1).to(trainer.device)
        out = trainer.render(view, feature_pixels=pix, sh_degree=trainer._active_sh(trainer.step))
        p, pa = psnr_and_aligned(out.rgb.clamp(0, 1).reshape(-1, 3), view.image.reshape(-1, 3))
        psnrs.append(p)
        aligned.append(pa)
        target = feature_targets(view, pix, W, H)
        cos = F.cosine_similarity(out.features, target, dim=-1)
        valid = out.alpha.reshape(-1)[pix] > 0.5
        coss.append(float(cos[valid].mean()) if valid.any() else 0.0)
    return {"psnr": float(np.mean(psnrs)) if psnrs else math.nan,
            "psnr_aligned": float(np.mean(aligned)) if aligned else math.nan,
            "feature_cosine": float(np.mean(coss)) if coss else math.nan}


# ---------------------------------------------------------------------- entry point


def initial_map(scene: Scene, cfg: TrainConfig, views: list[TrainView], rng: np.random.Generator) -> GaussianMap:
    pts, cols = scene.points, scene.colors
    if len(pts) == 0:
        raise MapError(f"{scene.root}: the scene has no initial points (no SfM points3D and no depth)")
    cap = min(cfg.max_init_points, cfg.max_gaussians // 2)  # leave half the budget to densification
    if len(pts) > cap:
        keep = rng.choice(len(pts), cap, replace=False)
        pts, cols = pts[keep], cols[keep]
    gm = GaussianMap.from_points(pts, cols, sh_degree=cfg.sh_degree, init_opacity=cfg.init_opacity, device=cfg.device)
    if cfg.feature_init == "sample":
        gm.features = sample_point_features(gm.means, views)
    return gm


def build_map(scene: Scene, config: Optional[TrainConfig] = None, out: Optional[Path] = None,
              progress: bool = True, resume: bool = True) -> GaussianMap:
    """Train a Feature-3DGS map of ``scene``; with ``out``, checkpoint there and save the map.

    Ctrl-C saves a checkpoint (with ``out``) and re-raises; calling again with the same
    ``out`` and settings resumes from it.
    """
    cfg = (config or TrainConfig()).resolved()
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    if not scene.mapping:
        raise GsplatlocError(f"{scene.root}: the scene has no mapping frames")
    t0 = time.time()
    need_depth = cfg.depth_weight > 0 or cfg.feature_init == "sample"
    views = prepare_views(scene.mapping, cfg, progress=progress, with_depth=need_depth)
    if cfg.sparse_depth_weight > 0 and len(scene.points):
        attach_sparse_depth(views, scene.points, cfg.sparse_depth_cell)
    t_feat = time.time() - t0
    extent = scene_extent(scene.mapping)
    ckpt = None
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        ckpt = Path(out) / CHECKPOINT
    state = _load_checkpoint(ckpt, cfg, progress) if resume else None
    if state is None:
        gm = initial_map(scene, cfg, views, rng)
    else:
        gm = GaussianMap(**{k: v for k, v in state["params"].items()})
    gm.meta.update({"scene": scene.name, "units": scene.units})
    trainer = Trainer(gm, views, cfg, extent)
    if state is not None:
        trainer.load_state_dict(state)
        if progress:
            tqdm.write(f"resuming from {ckpt} at step {trainer.step}")
    t_train0 = time.time()
    _train_loop(trainer, cfg, ckpt, progress)
    training = _training_meta(cfg, scene, extent, t_feat, time.time() - t_train0)
    if cfg.evaluate:
        t1 = time.time()
        if scene.queries:
            qviews = prepare_views(scene.queries, cfg, desc="query views", progress=progress)
            training["query"] = evaluate_views(trainer, qviews)
        training["train"] = evaluate_views(trainer, views[:: max(1, len(views) // 10)])
        training["time_s"]["evaluate"] = round(time.time() - t1, 2)
    if cfg.exposure:
        e = trainer.exposure_table()
        training["exposure"] = {"gain_min": float(np.exp(e[:, 0]).min()), "gain_max": float(np.exp(e[:, 0]).max()),
                                "bias_abs_max": float(np.abs(e[:, 1]).max())}
    gm = trainer.gaussian_map()
    gm.meta.update({"scene": scene.name, "units": scene.units, "training": training,
                    "feature_resolution": cfg.feature_max_side})
    if cfg.landmarks:
        from .landmarks import build_landmarks

        gm.landmarks = build_landmarks(gm, scene.mapping, get_extractor(cfg.device), cfg.feature_max_side,
                                       progress=progress)
        training["time_s"]["landmarks"] = gm.landmarks.meta["time_s"]
    if out is not None:
        gm.save(out)
        if ckpt is not None and ckpt.exists():
            ckpt.unlink()
    return gm


def _load_checkpoint(ckpt: Optional[Path], cfg: TrainConfig, progress: bool) -> Optional[dict]:
    """The checkpoint's state if there is one made with the same settings, else None."""
    if ckpt is None or not ckpt.is_file():
        return None
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if state.get("config") != _config_key(cfg):
        if progress:
            tqdm.write(f"{ckpt}: checkpoint was made with other settings; starting afresh")
        return None
    return state


def _train_loop(trainer: "Trainer", cfg: TrainConfig, ckpt: Optional[Path], progress: bool) -> None:
    """Steps up to ``cfg.iterations`` with a progress bar and periodic checkpoints; on
    Ctrl-C a checkpoint is saved (with ``ckpt``) and the interrupt re-raised."""
    bar = tqdm(total=cfg.iterations, initial=trainer.step, desc="training", disable=not progress, dynamic_ncols=True)
    try:
        while trainer.step < cfg.iterations:
            s = trainer.train_step()
            if s["msg"]:
                trainer.log.append({"step": trainer.step, "event": s["msg"].strip()})
            bar.update(1)
            if trainer.step % 10 == 0:
                bar.set_postfix(loss=f"{s['loss']:.4f}", feat=f"{s['feat']:.3f}", n=s["n"])
            if ckpt is not None and cfg.checkpoint_every and trainer.step % cfg.checkpoint_every == 0 \
                    and trainer.step < cfg.iterations:
                trainer.save_checkpoint(ckpt)
    except KeyboardInterrupt:
        bar.close()
        if ckpt is not None:
            trainer.save_checkpoint(ckpt)
            tqdm.write(f"interrupted at step {trainer.step}: checkpoint saved to {ckpt}; "
                       "run the same command again to resume")
        raise
    bar.close()


def _training_meta(cfg: TrainConfig, scene: Scene, extent: float, t_feat: float, t_train: float) -> dict:
    """The ``training`` record of map.json (settings and times; figures added later)."""
    return {
        "iterations": cfg.iterations, "max_side": cfg.max_side, "feature_max_side": cfg.feature_max_side,
        "feature_loss": cfg.feature_loss, "feature_init": cfg.feature_init, "sh_degree": cfg.sh_degree,
        "depth_weight": cfg.depth_weight, "sparse_depth_weight": cfg.sparse_depth_weight, "exposure": cfg.exposure,
        "opacity_reg": cfg.opacity_reg, "opaque_weight": cfg.opaque_weight, "opaque_threshold": cfg.opaque_threshold,
        "flat_weight": cfg.flat_weight,
        "seed": cfg.seed, "device": cfg.device,
        "num_mapping_frames": len(scene.mapping), "extent": extent,
        "time_s": {"xfeat": round(t_feat, 2), "train": round(t_train, 2)},
        "densify": cfg.densify.to_dict(),
    }
