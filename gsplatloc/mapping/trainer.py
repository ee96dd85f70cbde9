"""The Feature-3DGS optimiser: Gaussians with colour and XFeat descriptors fitted to posed images.

Optimisation follows 3DGS: per-parameter Adam learning rates, exponential decay of the
position learning rate (scaled by the scene extent), SH degree raised over time, and
densification through :class:`~.strategy.DensifyStrategy`. The loss of a step is
:func:`~.step.training_loss`. With the exposure model, every mapping view has a learned
log-gain and bias per channel, held at zero mean over the views, so that exposure and
white balance differing between the images are explained by them instead of being baked
into the Gaussians' colours.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from .config import LEARNING_RATES, SH_INCREASE_EVERY, TrainConfig
from .gaussians import GaussianMap
from .step import sample_feature_pixels, training_loss
from .strategy import DensifyStrategy
from .targets import TrainView


def adam(groups: list) -> torch.optim.Optimizer:
    """Adam with 3DGS's eps; the fused kernel where available."""
    try:
        return torch.optim.Adam(groups, eps=1e-15, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(groups, eps=1e-15)


class Trainer:
    """Optimises a :class:`GaussianMap` on prepared views; see the module docstring."""

    def __init__(self, gmap: GaussianMap, views: list[TrainView], cfg: TrainConfig, extent: float):
        self.cfg = cfg
        self.views = views
        self.extent = extent
        self.device = cfg.device
        self.params = {k: torch.nn.Parameter(v.detach().to(self.device).contiguous())
                       for k, v in gmap.tensors().items()}
        lrs = {k: LEARNING_RATES[k] for k in self.params}
        lrs["means"] = LEARNING_RATES["means"] * extent
        self.optimizer = adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in self.params.items()])
        self.step = 0
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.strategy = DensifyStrategy(cfg.densify, extent, generator=self.generator)
        self.order: list[int] = []
        self.meta = dict(gmap.meta)
        self.log: list[dict] = []
        # per view [2,3]: log-gain and bias per channel; separate parameters so that Adam
        # moves only the view of the step
        self.exposure = [torch.nn.Parameter(torch.zeros(2, 3, device=self.device)) for _ in views] \
            if cfg.exposure else []
        self.exposure_optimizer = self._exposure_adam() if self.exposure else None

    def _exposure_adam(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.exposure, lr=LEARNING_RATES["exposure"])

    # ------------------------------------------------------------------ schedule
    def _lr_means(self, step: int) -> float:
        t = min(step / max(self.cfg.iterations, 1), 1.0)
        lr0, lr1 = LEARNING_RATES["means"] * self.extent, LEARNING_RATES["means_final"] * self.extent
        return math.exp(math.log(lr0) * (1 - t) + math.log(lr1) * t)

    def active_sh(self, step: int) -> int:
        """The SH degree in use at ``step``."""
        return min(self.cfg.sh_degree, step // SH_INCREASE_EVERY)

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
        """Render the current Gaussians at ``view`` (features at ``feature_pixels`` [P], or all)."""
        from ..render import rasterize

        p = self.params
        deg = self.active_sh(self.step) if sh_degree is None else sh_degree
        H, W = view.image_u8.shape[:2]
        return rasterize(
            p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["opacity_logits"]),
            p["sh"][:, : (deg + 1) ** 2], view.viewmat, view.K, W, H,
            features=p["features"] if features else None, sh_degree=deg, feature_pixels=feature_pixels,
        )

    def train_step(self) -> dict:
        """One optimisation step on the next view; returns its losses, size and densification log line."""
        cfg = self.cfg
        index = self._next_view()
        view = self.views[index]
        H, W = view.image_u8.shape[:2]
        for g in self.optimizer.param_groups:
            if g["name"] == "means":
                g["lr"] = self._lr_means(self.step)
        pix = None
        if cfg.feature_weight > 0:
            pix = sample_feature_pixels(H * W, cfg.feature_fraction, self.generator, self.device)
        out = self.render(view, feature_pixels=pix, features=cfg.feature_weight > 0)
        self.strategy.step_pre_backward(out)
        loss, l1, floss = training_loss(cfg, out, view, self.apply_exposure(out.rgb, index), pix)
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
        """The current Gaussians as a map (detached copies)."""
        return GaussianMap(**{k: v.detach().clone() for k, v in self.params.items()}, meta=dict(self.meta))

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything a resumed run needs (tensors on the CPU); see checkpoint.py."""
        from .checkpoint import config_key

        return {
            "step": self.step,
            "params": {k: v.detach().cpu() for k, v in self.params.items()},
            "optimizer": self.optimizer.state_dict(),
            "strategy": {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in self.strategy.state_dict().items()},
            "generator": self.generator.get_state(),
            "order": list(self.order),
            "config": config_key(self.cfg),
            "log": self.log,
            "exposure": [e.detach().cpu() for e in self.exposure],
            "exposure_optimizer": self.exposure_optimizer.state_dict() if self.exposure_optimizer else None,
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from a :meth:`state_dict` made with the same settings."""
        self.step = int(state["step"])
        self.params = {k: torch.nn.Parameter(v.to(self.device)) for k, v in state["params"].items()}
        lrs = {g["name"]: g["lr"] for g in self.optimizer.param_groups}
        self.optimizer = adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in self.params.items()])
        self.optimizer.load_state_dict(state["optimizer"])
        self.strategy.load_state_dict({k: (v.to(self.device) if torch.is_tensor(v) else v)
                                       for k, v in state["strategy"].items()})
        self.generator.set_state(state["generator"])
        self.order = list(state["order"])
        self.log = list(state.get("log", []))
        if self.exposure:
            self.exposure = [torch.nn.Parameter(e.to(self.device)) for e in state["exposure"]]
            self.exposure_optimizer = self._exposure_adam()
            self.exposure_optimizer.load_state_dict(state["exposure_optimizer"])
