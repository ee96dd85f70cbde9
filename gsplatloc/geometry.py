"""Rotations, poses and projection shared by every stage.

Conventions (docs/conventions.md): a pose is world-to-camera ``x_cam = R X + t``,
OpenCV/COLMAP camera axes (x right, y down, z forward); quaternions are (w, x, y, z);
the camera centre is ``C = -R^T t``; a 3D camera point projects to
``(fx X/Z + cx, fy Y/Z + cy)`` with the centre of the top-left pixel at (0.5, 0.5).

Numpy versions work on float64 arrays; the ``*_torch`` versions are differentiable
and device-agnostic.
"""
from __future__ import annotations

import numpy as np
import torch

from .errors import GsplatlocError, SceneError

# --------------------------------------------------------------------------- numpy


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) [4] (normalised here) -> rotation matrix [3,3]."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise GsplatlocError(f"invalid quaternion {q.tolist()}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix [3,3] -> unit quaternion (w, x, y, z) [4] with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    """True when R [3,3] is finite, orthonormal (to ``tol``) and has determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R @ R.T - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1.0) < tol)


def check_rotation(R: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """Return R as float64 or raise a one-line error naming ``where``."""
    if not is_rotation(R, tol):
        raise SceneError(f"{where}: pose is not a rotation (R R^T != I or det != 1)")
    return np.asarray(R, dtype=np.float64)


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix to R [3,3] (SVD projection, det +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def c2w_to_w2c(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world 4x4 (or 3x4), OpenCV axes -> world-to-camera (R [3,3], t [3])."""
    c2w = np.asarray(c2w, dtype=np.float64)
    Rc = c2w[:3, :3]
    C = c2w[:3, 3]
    R = Rc.T
    return R, -R @ C


OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def opengl_c2w_to_w2c(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NeRF/OpenGL camera-to-world (x right, y up, z back) -> OpenCV world-to-camera."""
    c2w = np.asarray(c2w, dtype=np.float64).copy()
    c2w[:3, :3] = c2w[:3, :3] @ OPENGL_TO_OPENCV
    return c2w_to_w2c(c2w)


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre C = -R^T t [3] of a world-to-camera pose."""
    return -np.asarray(R).T @ np.asarray(t)


def viewmat(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 world-to-camera matrix from R [3,3], t [3]."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """PINHOLE K [3,3] (COLMAP convention)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def resize_intrinsics(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """K [3,3] of an image of ``width`` x ``height`` resized to ``new_width`` x ``new_height``.

    Exact in the COLMAP pixel convention (pixel centres at +0.5): rows 0 and 1 of K scale
    by the width and height ratios. Returns a new array."""
    K = np.array(K, dtype=np.float64)
    K[0] *= new_width / width
    K[1] *= new_height / height
    return K


def rot90_camera(K: np.ndarray, width: int, height: int, k: int = 1) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The camera of an image turned by ``k`` quarter turns counter-clockwise
    (``np.rot90(image, k)``): (K' [3,3], Rr [3,3], width', height').

    A point seen at camera coordinates X by the original camera is at Rr X in the turned
    one, so a world-to-camera pose (R, t) of the original becomes (Rr R, Rr t), and a pose
    found for the turned image maps back as (Rr^T R', Rr^T t'). Exact in the COLMAP pixel
    convention: one CCW turn sends the point (u, v) to (v, width - u)."""
    K = np.array(K, dtype=np.float64)
    Rr = np.eye(3)
    one = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for _ in range(int(k) % 4):
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        K = intrinsics_matrix(fy, fx, cy, width - cx)
        width, height = height, width
        Rr = one @ Rr
    return K, Rr, int(width), int(height)


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points [P,3] -> pixels [P,2] and camera depth z [P]."""
    Xc = np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a R_b^T in degrees (robust to rounding)."""
    c = (np.trace(np.asarray(R_a) @ np.asarray(R_b).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_from_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle [3] (radians) -> rotation [3,3]."""
    v = np.asarray(axis_angle, dtype=np.float64)
    th = np.linalg.norm(v)
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose of a camera at ``center`` looking at ``target`` (OpenCV axes).

    ``up`` is the world up direction; the camera's y axis points opposite to it.
    """
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)
    return R, -R @ c


# --------------------------------------------------------------------------- torch


def quat_to_rotmat_torch(q: torch.Tensor) -> torch.Tensor:
    """Quaternions (w, x, y, z) [...,4] (need not be unit) -> rotations [...,3,3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def skew_torch(v: torch.Tensor) -> torch.Tensor:
    """[...,3] -> skew-symmetric [...,3,3] with skew(v) @ u = v x u."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(v.shape[:-1] + (3, 3))


def so3_exp_torch(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle [...,3] -> rotation [...,3,3] (Rodrigues, stable near zero)."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    th = th2.clamp_min(1e-24).sqrt()
    small = th2 < 1e-8
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-24))
    Wx = skew_torch(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(Wx)
    return eye + a * Wx + b * (Wx @ Wx)
