"""PnP inside LO-RANSAC with non-linear refinement (poselib)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..geometry import project, quat_to_rotmat
from ..util.config import check_config
from ..util.constants import REFERENCE_SIDE_PX


@dataclass
class PnPConfig:
    max_reproj_error: float = 12.0  # pixels for a 640 px (longer side) image, scaled with the image size
    scale_with_image: bool = True
    max_iterations: int = 20_000  # the paper's RANSAC budget
    min_iterations: int = 100
    success_prob: float = 0.9999
    min_inliers: int = 30  # below this the query is "not localized" ...
    min_inlier_ratio: float = 0.08  # ... and below this fraction of the matches (noise gives ~4%)
    seed: int = 0

    def __post_init__(self) -> None:
        check_config(self, integers=("max_iterations", "min_iterations", "min_inliers", "seed"),
                     positive=("max_reproj_error", "max_iterations", "min_inliers"),
                     nonnegative=("min_iterations",), unit=("success_prob", "min_inlier_ratio"))


@dataclass
class PnPResult:
    R: Optional[np.ndarray]  # [3,3] world-to-camera, None on failure
    t: Optional[np.ndarray]  # [3]
    inliers: np.ndarray  # [M] bool
    num_inliers: int
    success: bool
    reason: str = ""

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / max(len(self.inliers), 1)


def pixel_scale(cfg: PnPConfig, width: int, height: int) -> float:
    """Pixels of a width x height image per pixel of the thresholds (given at 640 px)."""
    return max(width, height) / REFERENCE_SIDE_PX if cfg.scale_with_image else 1.0


def solve_pnp(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, width: int, height: int,
              cfg: Optional[PnPConfig] = None) -> PnPResult:
    """Absolute pose from 2D [M,2] (COLMAP pixel coordinates) - 3D [M,3] matches."""
    import poselib

    cfg = cfg or PnPConfig()
    points2d = np.ascontiguousarray(points2d, dtype=np.float64).reshape(-1, 2)
    points3d = np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 3)
    m = len(points2d)
    if m < max(4, cfg.min_inliers):
        return PnPResult(None, None, np.zeros(m, bool), 0, False, f"too few matches ({m} < {max(4, cfg.min_inliers)})")
    camera = {"model": "PINHOLE", "width": int(width), "height": int(height),
              "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
    thr = cfg.max_reproj_error * pixel_scale(cfg, width, height)
    ransac = {"max_reproj_error": float(thr), "max_iterations": int(cfg.max_iterations),
              "min_iterations": int(min(cfg.min_iterations, cfg.max_iterations)),
              "success_prob": float(cfg.success_prob), "seed": int(cfg.seed)}
    pose, info = poselib.estimate_absolute_pose(points2d, points3d, camera, ransac, {})
    inliers = np.asarray(info.get("inliers", []), dtype=bool)
    if inliers.shape != (m,):
        inliers = np.zeros(m, bool)
    n = int(inliers.sum())
    R = quat_to_rotmat(np.asarray(pose.q))
    t = np.asarray(pose.t, dtype=np.float64)
    need = max(cfg.min_inliers, int(np.ceil(cfg.min_inlier_ratio * m)))
    if n < need or not np.all(np.isfinite(t)):
        return PnPResult(R, t, inliers, n, False, f"too few PnP inliers ({n} of {m} matches, need {need})")
    return PnPResult(R, t, inliers, n, True)


def reprojection_sigma(res: PnPResult, points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray) -> float:
    """The keypoint noise of a successful PnP result, in pixels: the sigma of an isotropic 2D
    Gaussian whose residual lengths (Rayleigh distributed, median sigma sqrt(2 ln 2)) have
    the median of the inliers' reprojection errors (points2d [M,2], points3d [M,3], K [3,3]).
    The inliers are cut at the RANSAC threshold, so for noise near it this is an
    underestimate. nan without inliers."""
    if res.R is None or res.num_inliers == 0:
        return float("nan")
    uv, _ = project(np.asarray(points3d, np.float64)[res.inliers], res.R, res.t, K)  # inliers: in front
    err = np.linalg.norm(uv - np.asarray(points2d, np.float64)[res.inliers], axis=1)
    return float(np.median(err) / np.sqrt(2.0 * np.log(2.0)))
