"""How sure a localization is: signals of a pose (2D-3D match support, photometric
agreement) and a logistic model that turns them into a calibrated confidence in [0, 1].

The model's coefficients come from ``benchmarks/confidence.py`` (the pool it was fit on:
``benchmarks/results/cpu/confidence_pool.json``); docs/api.md describes the signals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..geometry import project

#: the grid (columns, rows) over the image whose cells with a supporting match give ``coverage``
COVERAGE_GRID = (8, 6)

#: signals of a pose found by Coarse (matches available) and their model (benchmarks/confidence.py
#: fit on benchmarks/results/cpu/confidence_pool.json, figures in confidence_fit.json)
MATCH_SIGNALS = ("log_inliers", "coverage", "ncc", "ncc_half")
MATCH_COEF = (1.768, 3.6128, 4.5886, 5.0216)
MATCH_BIAS = -16.4852
#: signals of a pose refined from a prior (no matches: tracking) and their model, same provenance
PHOTO_SIGNALS = ("ncc", "ncc_half")
PHOTO_COEF = (7.3163, 8.0929)
PHOTO_BIAS = -11.5108


@dataclass
class Matches:
    """Coarse's 2D-3D matches of a query: pixels [M,2], world points [M,3], and the
    inlier threshold in pixels that support at a pose is counted with."""

    points2d: np.ndarray
    points3d: np.ndarray
    threshold_px: float


def match_support(m: Matches, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int) -> dict:
    """Support of pose (R [3,3], t [3]) by the matches: ``inliers`` (matches reprojecting
    within the threshold, in front of the camera), ``inlier_ratio``, ``coverage`` (fraction
    of :data:`COVERAGE_GRID` cells over the width x height image holding such a match)."""
    n = len(m.points2d)
    if n == 0:
        return {"inliers": 0, "inlier_ratio": 0.0, "coverage": 0.0}
    uv, z = project(m.points3d, R, t, K)
    with np.errstate(invalid="ignore"):
        ok = (z > 0) & (np.linalg.norm(uv - m.points2d, axis=1) < m.threshold_px)
    p = m.points2d[ok]
    gx, gy = COVERAGE_GRID
    cx = np.clip((p[:, 0] / width * gx).astype(int), 0, gx - 1)
    cy = np.clip((p[:, 1] / height * gy).astype(int), 0, gy - 1)
    cells = len(np.unique(cy * gx + cx))
    return {"inliers": int(ok.sum()), "inlier_ratio": float(ok.sum() / n), "coverage": cells / (gx * gy)}


def features(signals: dict, names: tuple) -> np.ndarray:
    """The model inputs [len(names)] from a signals dict (``log_inliers`` = log(1 + inliers))."""
    out = []
    for k in names:
        if k == "log_inliers":
            out.append(math.log1p(max(0, signals.get("inliers", 0))))
        else:
            out.append(float(signals.get(k, -1.0)))
    return np.asarray(out, dtype=np.float64)


def logistic(x: np.ndarray, coef, bias: float) -> float:
    """sigmoid(coef . x + bias) as a Python float in [0, 1]."""
    s = float(np.dot(np.asarray(coef, np.float64), x) + bias)
    return float(1.0 / (1.0 + math.exp(-s))) if s > -700 else 0.0


def confidence(signals: dict) -> float:
    """The calibrated probability that the pose the signals describe is right: the match
    model where the signals hold match support, the photometric one otherwise."""
    if "inliers" in signals:
        return logistic(features(signals, MATCH_SIGNALS), MATCH_COEF, MATCH_BIAS)
    return logistic(features(signals, PHOTO_SIGNALS), PHOTO_COEF, PHOTO_BIAS)


def low_confidence_reason(conf: float, threshold: float) -> str:
    """The reason of a result refused for low confidence, e.g. ``low confidence 0.31 < 0.50``."""
    return f"low confidence {conf:.2f} < {threshold:.2f}"


def pose_signals(loc, image: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, timer,
                 matches: Optional[Matches]) -> dict:
    """Every signal of the pose (R, t) for the query image (RGB uint8 [H,W,3], K [3,3]) on
    the localizer ``loc``: NCC at the verification scale and at half of it, and the match
    support when ``matches`` is given."""
    ncc, ncc_half = loc.verify_scales(image, R, t, K, timer)
    sig = {"ncc": ncc, "ncc_half": ncc_half}
    if matches is not None:
        sig.update(match_support(matches, R, t, K, image.shape[1], image.shape[0]))
    return sig
