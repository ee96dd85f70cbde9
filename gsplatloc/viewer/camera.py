"""Where the viewer looks from: the scene's up direction and size, and the first view
(the first mapping camera's pose, or the map's centre without a scene). Plain numpy."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..geometry import camera_center, rotmat_to_quat

# frustum size as a fraction of the camera spread (or of a quarter of the map's extent)
FRUSTUM_FRACTION = 0.04
# the map's centre and extent ignore the outer 2 % of the Gaussians on each axis
EXTENT_PERCENTILE = 2.0


@dataclass(frozen=True)
class SceneFrame:
    """The scene's ``up`` direction [3] (unit), the map's ``center`` [3] and ``extent``
    (the diagonal of its 2..98 percentile box) and the frusta's ``frustum_scale``."""

    up: np.ndarray
    center: np.ndarray
    extent: float
    frustum_scale: float


@dataclass(frozen=True)
class ViewPose:
    """A viser camera: ``position``, ``look_at`` and ``up`` [3] in world coordinates and
    ``fov``, the vertical field of view in radians."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float


def c2w_wxyz(R: np.ndarray) -> np.ndarray:
    """viser's orientation (camera-to-world quaternion, w x y z) of a world-to-camera
    rotation ``R`` [3,3]; viser's cameras use the OpenCV axes too (x right, y down, z forward)."""
    return rotmat_to_quat(np.asarray(R, dtype=np.float64).T)


def vertical_fov(K: np.ndarray, height: int) -> float:
    """Vertical field of view (radians) of intrinsics ``K`` [3,3] for ``height`` pixels."""
    return 2.0 * math.atan2(height / 2.0, float(K[1, 1]))


def scene_frame(centers: np.ndarray, frames: Sequence) -> SceneFrame:
    """The frame of Gaussian ``centers`` [N,3] and camera ``frames`` (``R``, ``center``;
    may be empty): up is the opposite of the cameras' mean y axis (OpenCV: y down), +z
    without cameras."""
    m = np.asarray(centers, dtype=np.float64)
    lo, hi = np.percentile(m, EXTENT_PERCENTILE, axis=0), np.percentile(m, 100 - EXTENT_PERCENTILE, axis=0)
    center, extent = (lo + hi) / 2, float(max(np.linalg.norm(hi - lo), 1e-6))
    up = np.array([0.0, 0.0, 1.0])
    scale = FRUSTUM_FRACTION * extent
    if len(frames):
        mean_up = -np.mean([f.R[1] for f in frames], axis=0)
        if np.linalg.norm(mean_up) > 1e-6:
            up = mean_up / np.linalg.norm(mean_up)
        cams = np.array([f.center for f in frames])
        spread = float(np.linalg.norm(cams.max(0) - cams.min(0)))
        scale = float(np.clip(FRUSTUM_FRACTION * max(spread, 0.25 * extent), 1e-3 * extent, 0.08 * extent))
    return SceneFrame(up, center, extent, scale)


def look_distance(R: np.ndarray, t: np.ndarray, centers: np.ndarray, fallback: float) -> float:
    """Median depth of the Gaussian ``centers`` [N,3] in front of camera (``R``, ``t``):
    the distance of the point the view orbits; ``fallback`` when none is in front."""
    z = (np.asarray(centers, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + t)[:, 2]
    z = z[z > 1e-6]
    return float(np.median(z)) if len(z) else float(fallback)


def frame_view(frame, centers: np.ndarray, fallback_distance: float) -> ViewPose:
    """The view of a scene ``frame`` (world-to-camera ``R``, ``t``, intrinsics ``K``):
    its centre, looking along its z axis with its -y axis up and its vertical field of view."""
    R, t = np.asarray(frame.R, dtype=np.float64), np.asarray(frame.t, dtype=np.float64)
    position = camera_center(R, t)
    distance = look_distance(R, t, centers, fallback_distance)
    return ViewPose(position, position + distance * R[2], -R[1], vertical_fov(frame.K, frame.camera.height))


def overview(frame: SceneFrame) -> ViewPose:
    """Looking at the map's centre from above one of its sides (viser's default 75 degree
    field of view)."""
    up = frame.up
    side = np.eye(3)[int(np.argmin(np.abs(up)))]
    side = side - (side @ up) * up
    side /= np.linalg.norm(side)
    position = frame.center + frame.extent * (0.55 * side + 0.5 * up)
    return ViewPose(position, np.asarray(frame.center, dtype=np.float64), up, math.radians(75.0))


def apply_view(camera, pose: ViewPose) -> None:
    """Set viser's ``server.initial_camera`` (new clients' first view and "Reset View") to ``pose``."""
    camera.fov = float(pose.fov)
    camera.position = tuple(float(v) for v in pose.position)
    camera.look_at = tuple(float(v) for v in pose.look_at)
    camera.up = tuple(float(v) for v in pose.up)
