"""Mapping settings: :class:`TrainConfig`, the CPU / CUDA defaults and the fixed training constants."""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Optional

from ..util import resolve_device
from ..util.config import ConfigError, check_config
from ..util.constants import REFERENCE_SIDE_PX
from ..util.device import check_device_name
from .strategy import DensifyConfig

#: Adam learning rates per parameter group (3DGS's); ``means`` is scaled by the scene extent
#: and decays exponentially to ``means_final`` over the run; ``exposure``: the per-view gains
LEARNING_RATES = {"means": 1.6e-4, "means_final": 1.6e-6, "quats": 1e-3, "log_scales": 5e-3,
                  "opacity_logits": 5e-2, "sh": 2.5e-3, "features": 5e-3, "exposure": 2e-2}
#: steps between raising the active SH degree by one
SH_INCREASE_EVERY = 400
#: weight of D-SSIM against L1 in the colour loss (3DGS's lambda)
LAMBDA_DSSIM = 0.2
#: opacity of the initial Gaussians
INIT_OPACITY = 0.1
#: at most this many scene points seed the map (a random subset beyond it)
MAX_INIT_POINTS = 100_000
#: px: the sparse depth targets keep the nearest scene point per cell of this size
SPARSE_DEPTH_CELL = 4
#: steps between checkpoints written to ``OUT/checkpoint.pt``
CHECKPOINT_EVERY = 500


@dataclass
class TrainConfig:
    """Mapping settings. Defaults are the CPU settings (minutes for ~50 images)."""

    iterations: int = 2000
    """Training steps (one mapping view each)."""
    render_side: int = 640
    """Longer side (px) of the training renders; the warp refinement later runs at it."""
    feature_side: int = REFERENCE_SIDE_PX
    """Longer side (px) the XFeat targets are computed at; queries are matched at it."""
    sh_degree: int = 3
    """Highest SH degree of the colours (0..3)."""
    feature_weight: float = 1.0
    """Weight of the L1 loss of rendered against XFeat features (0: colour only)."""
    feature_fraction: float = 1.0 / 16
    """Share of the rendered pixels the feature loss samples each step."""
    depth_weight: float = 0.0
    """Weight of an L1 loss on rendered depth where the scene has sensor depth (0 = off)."""
    sparse_depth_weight: float = 0.5
    """Weight of the relative depth error at the scene's 3D points (SfM); see docs/benchmarks.md."""
    opaque_weight: float = 0.1
    """Weight of an L1 loss on (1 - rendered alpha): opaque surfaces, not half-transparent layers."""
    max_gaussians: int = 80_000
    """Gaussian budget of the densification (the CUDA defaults allow 1M)."""
    densify: Optional[DensifyConfig] = None
    """The densification schedule; None: ``DensifyConfig.for_iterations(iterations, max_gaussians)``."""
    exposure: bool = True
    """Learn a colour gain and bias per mapping image (auto-exposure cameras)."""
    landmarks: bool = True
    """Build the landmarks Coarse matches against (mapping/landmarks.py) after training."""
    evaluate: bool = True
    """Record PSNR and feature cosine of query and training views in map.json."""
    seed: int = 0
    """Seed of every random choice of training."""
    device: str = "auto"
    """auto, cpu, cuda or cuda:N."""

    def __post_init__(self) -> None:
        check_config(self, integers=("iterations", "render_side", "feature_side", "sh_degree", "max_gaussians",
                                     "seed"),
                     positive=("iterations", "render_side", "feature_side", "max_gaussians", "feature_fraction"),
                     nonnegative=("feature_weight", "depth_weight", "sparse_depth_weight", "opaque_weight"),
                     unit=("feature_fraction",))
        if not 0 <= self.sh_degree <= 3:
            raise ConfigError(f"TrainConfig.sh_degree = {self.sh_degree}: must be 0..3")
        check_device_name(self.device)

    def resolved(self) -> "TrainConfig":
        """This config with the densification schedule filled in and the device resolved."""
        dens = self.densify or DensifyConfig.for_iterations(self.iterations, self.max_gaussians)
        return dataclasses.replace(self, densify=dens, device=resolve_device(self.device))

    def with_max_side(self, px: int) -> "TrainConfig":
        """``--max-side PX``: XFeat targets (and so the queries) at PX, renders at most PX."""
        return dataclasses.replace(self, feature_side=px, render_side=min(self.render_side, px))

    def to_dict(self) -> dict:
        return asdict(self)


def cpu_or_gpu_defaults(device: str = "auto") -> TrainConfig:
    """CPU defaults (2000 steps, 640 px renders, at most 80k Gaussians), or on CUDA the
    paper's 15k steps with up to 1M Gaussians."""
    dev = resolve_device(device)
    if dev.startswith("cuda"):
        return TrainConfig(iterations=15_000, render_side=640, feature_side=640, max_gaussians=1_000_000, device=dev)
    return TrainConfig(device=dev)
