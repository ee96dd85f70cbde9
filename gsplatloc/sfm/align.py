"""Pose accuracy of an SfM reconstruction up to its 7-DoF gauge: similarity alignment
(Umeyama) and pose errors after a rotation-first alignment."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["similarity_align", "aligned_pose_errors"]


def similarity_align(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama): (s, R [3,3], t [3]) with dst ~ s R src + t.

    src, dst: [N,3] corresponding points, N >= 3 and not all collinear.
    """
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"similarity_align: need >= 3 point pairs, got {len(src)} and {len(dst)}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    if var <= 0:
        raise ValueError("similarity_align: the source points coincide")
    s = float(np.trace(np.diag(S) @ D) / var)
    t = md - s * R @ ms
    return s, R, t


def aligned_pose_errors(est: dict, ref: dict) -> dict:
    """Pose accuracy of ``est`` against ``ref`` after a similarity alignment (the 7-DoF
    gauge of SfM). Both map an image name to a world-to-camera (R [3,3], t [3]); the
    names they share are compared (at least 3).

    The gauge rotation is the chordal mean of R_ref^T R_est over the cameras (well
    conditioned with any camera path), then scale and translation are the least-squares
    fit of the camera centres under that rotation. (An Umeyama fit of the centres alone
    is ill-conditioned when the centres are close to a line or a flat arc, e.g. a
    walk-through: its rotation then absorbs centre noise and every camera shows the same
    spurious rotation error.)

    Returns {"names", "center_error" [N] (in ``ref`` units), "rotation_deg" [N],
    "scale", "scene_size" (largest distance between ``ref`` centres),
    "median_center_error", "median_center_error_pct" (% of scene_size),
    "median_rotation_deg", "max_center_error", "max_rotation_deg"}.
    """
    names = sorted(set(est) & set(ref))
    if len(names) < 3:
        raise ValueError(f"aligned_pose_errors: {len(names)} common images, need >= 3")
    Re = np.array([np.asarray(est[n][0], np.float64) for n in names])
    Rr = np.array([np.asarray(ref[n][0], np.float64) for n in names])
    ce = np.array([-Re[i].T @ np.asarray(est[n][1], np.float64) for i, n in enumerate(names)])
    cr = np.array([-Rr[i].T @ np.asarray(ref[n][1], np.float64) for i, n in enumerate(names)])
    # gauge rotation: X_ref = s Ra X_est + ta  =>  R_ref = R_est Ra^T  =>  Ra = R_ref^T R_est
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", Rr, Re))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    Ra = U @ D @ Vt
    a, b = ce - ce.mean(0), cr - cr.mean(0)
    denom = float((a ** 2).sum())
    s = float(np.einsum("ni,ni->", a @ Ra.T, b) / denom) if denom > 0 else 1.0
    ta = cr.mean(0) - s * Ra @ ce.mean(0)
    aligned = s * ce @ Ra.T + ta
    cerr = np.linalg.norm(aligned - cr, axis=1)
    rerr = []
    for i in range(len(names)):
        D_ = Re[i] @ Ra.T @ Rr[i].T
        w = np.array([D_[2, 1] - D_[1, 2], D_[0, 2] - D_[2, 0], D_[1, 0] - D_[0, 1]])
        rerr.append(math.degrees(math.atan2(0.5 * np.linalg.norm(w), 0.5 * (np.trace(D_) - 1.0))))  # exact near 0
    rerr = np.array(rerr)
    size = float(max(np.linalg.norm(cr[:, None] - cr[None], axis=2).max(), 1e-12))
    return {
        "names": names, "center_error": cerr, "rotation_deg": rerr, "scale": s, "scene_size": size,
        "median_center_error": float(np.median(cerr)), "median_center_error_pct": float(100 * np.median(cerr) / size),
        "median_rotation_deg": float(np.median(rerr)), "max_center_error": float(cerr.max()),
        "max_rotation_deg": float(rerr.max()),
    }
