"""``build_map``: the whole mapping job of a scene, from its frames to the saved map.

XFeat targets of every mapping view, the initial Gaussians at the scene's points, the
training loop (seedable, with a tqdm bar, periodic checkpoints to ``OUT/checkpoint.pt``
and resuming from them), the figures of map.json's ``training`` record, and the landmarks.
"""
from __future__ import annotations

import math
import random
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..data.scene import Scene
from ..errors import GsplatlocError, MapError
from ..features import get_extractor
from .checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint
from .config import CHECKPOINT_EVERY, INIT_OPACITY, MAX_INIT_POINTS, TrainConfig
from .gaussians import GaussianMap
from .losses import psnr_and_aligned
from .targets import TrainView, attach_sparse_depth, feature_targets, prepare_views, sample_point_features, \
    scene_extent
from .trainer import Trainer


def initial_map(scene: Scene, cfg: TrainConfig, views: list[TrainView], rng: np.random.Generator) -> GaussianMap:
    """Gaussians at the scene's points (a random subset within half the budget), their
    descriptors sampled from the XFeat maps of the views that see them."""
    pts, cols = scene.points, scene.colors
    if len(pts) == 0:
        raise MapError(f"{scene.root}: the scene has no initial points (no SfM points3D and no depth)")
    cap = min(MAX_INIT_POINTS, cfg.max_gaussians // 2)  # leave half the budget to densification
    if len(pts) > cap:
        keep = rng.choice(len(pts), cap, replace=False)
        pts, cols = pts[keep], cols[keep]
    gm = GaussianMap.from_points(pts, cols, sh_degree=cfg.sh_degree, init_opacity=INIT_OPACITY, device=cfg.device)
    gm.features = sample_point_features(gm.means, views)
    return gm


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
        out = trainer.render(view, feature_pixels=pix, sh_degree=trainer.active_sh(trainer.step))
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
    views = prepare_views(scene.mapping, cfg, progress=progress, with_depth=True)
    if cfg.sparse_depth_weight > 0 and len(scene.points):
        attach_sparse_depth(views, scene.points)
    t_feat = time.time() - t0
    extent = scene_extent(scene.mapping)
    ckpt = None
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        ckpt = Path(out) / CHECKPOINT
    state = load_checkpoint(ckpt, cfg, progress) if resume else None
    trainer = _start(scene, cfg, views, extent, state, rng)
    if progress and state is not None:
        tqdm.write(f"resuming from {ckpt} at step {trainer.step}")
    t_train0 = time.time()
    _train_loop(trainer, cfg, ckpt, progress)
    training = _training_meta(cfg, scene, extent, t_feat, time.time() - t_train0)
    _record_figures(training, trainer, scene, cfg, views, progress)
    gm = trainer.gaussian_map()
    gm.meta.update({"scene": scene.name, "units": scene.units, "training": training,
                    "feature_resolution": cfg.feature_side})
    if cfg.landmarks:
        from .landmarks import build_landmarks

        gm.landmarks = build_landmarks(gm, scene.mapping, get_extractor(cfg.device), cfg.feature_side,
                                       progress=progress)
        training["time_s"]["landmarks"] = gm.landmarks.meta["time_s"]
    if out is not None:
        gm.save(out)
        if ckpt is not None and ckpt.exists():
            ckpt.unlink()
    return gm


def _start(scene: Scene, cfg: TrainConfig, views: list[TrainView], extent: float, state: Optional[dict],
           rng: np.random.Generator) -> Trainer:
    """The trainer: on the initial map, or continuing from a checkpoint's ``state``."""
    if state is None:
        gm = initial_map(scene, cfg, views, rng)
    else:
        gm = GaussianMap(**{k: v for k, v in state["params"].items()})
    gm.meta.update({"scene": scene.name, "units": scene.units})
    trainer = Trainer(gm, views, cfg, extent)
    if state is not None:
        trainer.load_state_dict(state)
    return trainer


def _train_loop(trainer: Trainer, cfg: TrainConfig, ckpt: Optional[Path], progress: bool) -> None:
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
            if ckpt is not None and trainer.step % CHECKPOINT_EVERY == 0 and trainer.step < cfg.iterations:
                save_checkpoint(trainer, ckpt)
    except KeyboardInterrupt:
        bar.close()
        if ckpt is not None:
            save_checkpoint(trainer, ckpt)
            tqdm.write(f"interrupted at step {trainer.step}: checkpoint saved to {ckpt}; "
                       "run the same command again to resume")
        raise
    bar.close()


def _training_meta(cfg: TrainConfig, scene: Scene, extent: float, t_feat: float, t_train: float) -> dict:
    """The ``training`` record of map.json (settings and times; figures added later)."""
    return {
        "iterations": cfg.iterations, "render_side": cfg.render_side, "feature_side": cfg.feature_side,
        "sh_degree": cfg.sh_degree, "depth_weight": cfg.depth_weight, "sparse_depth_weight": cfg.sparse_depth_weight,
        "exposure": cfg.exposure, "opaque_weight": cfg.opaque_weight, "seed": cfg.seed, "device": cfg.device,
        "num_mapping_frames": len(scene.mapping), "extent": extent,
        "time_s": {"xfeat": round(t_feat, 2), "train": round(t_train, 2)},
        "densify": cfg.densify.to_dict(),
    }


def _record_figures(training: dict, trainer: Trainer, scene: Scene, cfg: TrainConfig, views: list[TrainView],
                    progress: bool) -> None:
    """Add the query / training view figures and the exposure model's range to ``training``."""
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
