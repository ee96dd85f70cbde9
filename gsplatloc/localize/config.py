"""The localizer's settings: what a user chooses per map or per deployment."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

from ..util.config import ConfigError, check_config
from .pnp import PnPConfig
from .warp_config import WarpConfig


@dataclass
class LocalizerConfig:
    top_k: int = 1000
    """XFeat keypoints per query for Coarse (the paper's setting)."""
    max_side: Optional[int] = None
    """Queries are resized to this longer side (None: the map's feature resolution)."""
    ratio: Optional[float] = 0.95
    """Lowe's ratio on cosine distances for Coarse's matches (None: off, as in the paper)."""
    pnp: PnPConfig = field(default_factory=PnPConfig)
    """PnP-RANSAC of Coarse (and the base of Fine's)."""
    verify_ncc: Optional[float] = 0.5
    """Smallest NCC of the query and a render at the Coarse pose to accept it (None: no verification)."""
    min_confidence: float = 0.4
    """A pose is returned as localized only when its confidence (0..1) is at least this."""
    coarse_targets: Literal["auto", "landmarks", "gaussians"] = "auto"
    """What Coarse matches: the map's landmarks ("auto": when it has them) or the Gaussians' features (the paper)."""
    roll_search: bool = True
    """When Coarse fails upright, try the query turned by 90/180/270 degrees (needs verify_ncc)."""
    fine_matching: Literal["auto", "landmarks", "features"] = "auto"
    """What Fine matches at its pose: projected landmarks ("auto": when the map has them) or the rendered feature map (the paper)."""
    fine_iterations: int = 5
    """Fine's render -> match -> PnP iterations at most (the paper's setting)."""
    fine_warp: Literal["auto", "on", "off"] = "auto"
    """Fine ends with the photometric warp: always, never, or "auto" where the map's photometry explains the query."""
    fine_mean_with_base: bool = True
    """Fine's pose is the mean of its own refined pose and Base's (one more warp)."""
    warp: WarpConfig = field(default_factory=WarpConfig)
    """The photometric warp refinement (Base, and the end of Fine)."""
    warp_max_side: Optional[int] = None
    """Longer side the warp runs at (None: the map's training render side)."""
    backend: str = "auto"
    """Render backend, see gsplatloc.render.resolve_backend."""

    def __post_init__(self) -> None:
        check_config(self, integers=("top_k", "max_side", "fine_iterations", "warp_max_side"),
                     positive=("top_k", "max_side", "warp_max_side"), nonnegative=("fine_iterations",),
                     unit=("ratio",))
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ConfigError(f"LocalizerConfig.min_confidence = {self.min_confidence}: must be in [0, 1]")
        if self.verify_ncc is not None and not -1.0 <= self.verify_ncc <= 1.0:
            raise ConfigError(f"LocalizerConfig.verify_ncc = {self.verify_ncc}: must be in [-1, 1] or None")
        from ..render.rasterize import BACKENDS

        if self.backend not in BACKENDS:
            raise ConfigError(f"LocalizerConfig.backend = {self.backend!r}: expected one of {', '.join(BACKENDS)}")
