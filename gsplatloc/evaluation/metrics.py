"""Pose-error metrics as localization papers (hloc, ACE) compute them.

Translation error is the distance between camera CENTRES (C = -R^T t), not between t
vectors; rotation error is the angle of R_est R_gt^T in degrees. A query that failed to
localize has infinite error. Recall thresholds are strict ("<").
"""
from __future__ import annotations

import math
from typing import Iterable, Optional, Sequence

import numpy as np

from ..geometry import camera_center, rotation_angle_deg

# (name, cm, deg) in the order of the report contract (docs/report.md)
RECALL_THRESHOLDS: tuple[tuple[str, float, float], ...] = (
    ("10cm_5deg", 10.0, 5.0),
    ("5cm_5deg", 5.0, 5.0),
    ("2cm_2deg", 2.0, 2.0),
    ("1cm_1deg", 1.0, 1.0),
)


def pose_error(
    R_est: Optional[np.ndarray], t_est: Optional[np.ndarray], R_gt: np.ndarray, t_gt: np.ndarray
) -> tuple[float, float]:
    """(translation in scene units, rotation in degrees); (inf, inf) when no estimate."""
    if R_est is None or t_est is None:
        return math.inf, math.inf
    R_est = np.asarray(R_est, dtype=np.float64)
    t_est = np.asarray(t_est, dtype=np.float64)
    if not (np.all(np.isfinite(R_est)) and np.all(np.isfinite(t_est))):
        return math.inf, math.inf
    dt = float(np.linalg.norm(camera_center(R_est, t_est) - camera_center(R_gt, t_gt)))
    return dt, rotation_angle_deg(R_est, R_gt)


def recall(trans_cm: Sequence[float], rot_deg: Sequence[float], max_cm: float, max_deg: float) -> float:
    """Fraction of queries with translation < max_cm AND rotation < max_deg (strict)."""
    t = np.asarray(trans_cm, dtype=np.float64)
    r = np.asarray(rot_deg, dtype=np.float64)
    if t.size == 0:
        return 0.0
    return float(np.mean((t < max_cm) & (r < max_deg)))


def median(values: Iterable[float]) -> float:
    """Median that keeps infinities (failed queries) in the ranking; nan for no values."""
    v = np.asarray(list(values), dtype=np.float64)
    return float(np.median(v)) if v.size else math.nan


def summarize(trans_cm: Sequence[float], rot_deg: Sequence[float]) -> dict:
    """Median errors and the four recalls of the report contract."""
    return {
        "median_translation_cm": median(trans_cm),
        "median_rotation_deg": median(rot_deg),
        "recall": {name: recall(trans_cm, rot_deg, cm, deg) for name, cm, deg in RECALL_THRESHOLDS},
    }
