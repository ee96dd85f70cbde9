"""What a localization returns, and the per-stage timer its timing comes from."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from ..geometry import camera_center, rotmat_to_quat

#: the timed stages of a localization (seconds each in LocalizationResult.timing)
STAGES = ("features", "matching", "pnp", "render", "refine", "total")


@dataclass
class LocalizationResult:
    """Outcome for one query. ``R`` [3,3], ``t`` [3] world-to-camera, None if not localized;
    ``confidence`` in [0, 1] on every result (gsplatloc.localize.confidence)."""

    name: str
    localized: bool
    R: Optional[np.ndarray]
    t: Optional[np.ndarray]
    num_inliers: int
    timing: dict
    diagnostics: dict = field(default_factory=dict)
    reason: str = ""
    confidence: float = 0.0
    """Probability in [0, 1] that the pose is right (0.0 where no pose was solved)."""

    @property
    def qvec(self) -> np.ndarray:
        return rotmat_to_quat(self.R)

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.R, self.t)

    def pose_line(self) -> str:
        """``name qw qx qy qz tx ty tz`` (hloc's format)."""
        q, t = self.qvec, self.t
        return f"{self.name} " + " ".join(f"{v:.10g}" for v in (*q, *t))


class StageTimer:
    """Seconds spent per stage (:data:`STAGES`); on CUDA each stage ends with a synchronize."""

    def __init__(self, device: torch.device):
        self.t = {k: 0.0 for k in STAGES}
        self.sync = device.type == "cuda"

    def add(self, key: str, t0: float) -> float:
        """Add the time since ``t0`` (a ``time.perf_counter()``) to ``key``; returns now."""
        if self.sync:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.t[key] += now - t0
        return now
