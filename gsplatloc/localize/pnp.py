"""PnP inside LO-RANSAC with non-linear refinement (poselib)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..geometry import project, quat_to_rotmat
from ..util.config import check_config
from ..util.constants import REFERENCE_SIDE_PX


#: RANSAC iterations at least, its stopping confidence and its random seed
RANSAC_MIN_ITERATIONS, RANSAC_SUCCESS_PROB, RANSAC_SEED = 100, 0.9999, 0
#: below this fraction of the matches as inliers a pose is refused
MIN_INLIER_RATIO = 0.03


@dataclass
class PnPConfig:
    max_reproj_error: float = 12.0
    """RANSAC inlier threshold in pixels of a 640 px (longer side) image, scaled with the image size."""
    max_iterations: int = 20_000
    """RANSAC iterations at most (the paper's budget)."""
    min_inliers: int = 20
    """Below this many inliers the query is not localized."""

    def __post_init__(self) -> None:
        check_config(self, integers=("max_iterations", "min_inliers"),
                     positive=("max_reproj_error", "max_iterations", "min_inliers"))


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


def pixel_scale(width: int, height: int) -> float:
    """Pixels of a width x height image per pixel of the thresholds (given at 640 px)."""
    return max(width, height) / REFERENCE_SIDE_PX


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
    thr = cfg.max_reproj_error * pixel_scale(width, height)
    ransac = {"max_reproj_error": float(thr), "max_iterations": int(cfg.max_iterations),
              "min_iterations": int(min(RANSAC_MIN_ITERATIONS, cfg.max_iterations)),
              "success_prob": float(RANSAC_SUCCESS_PROB), "seed": int(RANSAC_SEED)}
    pose, info = poselib.estimate_absolute_pose(points2d, points3d, camera, ransac, {})
    inliers = np.asarray(info.get("inliers", []), dtype=bool)
    if inliers.shape != (m,):
        inliers = np.zeros(m, bool)
    n = int(inliers.sum())
    R = quat_to_rotmat(np.asarray(pose.q))
    t = np.asarray(pose.t, dtype=np.float64)
    need = max(cfg.min_inliers, int(np.ceil(MIN_INLIER_RATIO * m)))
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
