"""The viewer's scene nodes: camera frusta, an estimate's frustum, its error line to the
ground truth and the label of a failure. ``handles`` maps node names to viser's handles."""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..geometry import camera_center
from .camera import c2w_wxyz, vertical_fov
from .poses import error_color
from .records import Estimate, Query


def add_frustum(scene, handles: dict[str, Any], name: str, R: np.ndarray, t: np.ndarray, q_or_frame,
                color, scale: float, image: Optional[np.ndarray] = None):
    """A frustum ``name`` at world-to-camera ``R``, ``t`` with the intrinsics of a
    :class:`Query` or scene frame (``K`` [3,3] and its size), ``scale`` deep."""
    width, height = _size(q_or_frame)
    h = scene.add_camera_frustum(
        name, fov=vertical_fov(q_or_frame.K, height), aspect=width / height, scale=scale, thickness=1.5,
        thickness_units="screen", color=color, image=image, wxyz=c2w_wxyz(R), position=camera_center(R, t))
    handles[name] = h
    return h


def _size(q_or_frame) -> tuple[int, int]:
    if isinstance(q_or_frame, Query):
        return q_or_frame.width, q_or_frame.height
    return q_or_frame.camera.width, q_or_frame.camera.height


def estimate_nodes(base: str, key: str) -> tuple[str, str, str]:
    """Node names of an estimate under ``base`` (``/estimates/VARIANT``): its frustum,
    its error line and its failure label."""
    return f"{base}/{key}", f"{base}/error/{key}", f"{base}/failed/{key}"


def draw_estimate(scene, handles: dict[str, Any], base: str, q: Query, est: Estimate, color,
                  scale: float, thumb: Optional[np.ndarray]):
    """Draw ``est`` of query ``q``: a localized one as a frustum (and a line to the
    ground truth coloured by its error), a failed one as a label at the ground truth.
    Returns the frustum's handle (None without one)."""
    frustum_name, line_name, label_name = estimate_nodes(base, q.key)
    if est.localized and est.R is not None:
        h = add_frustum(scene, handles, frustum_name, est.R, est.t, q, color, scale, image=thumb)
        if q.R is not None:
            seg = np.stack([camera_center(est.R, est.t), camera_center(q.R, q.t)])[None].astype(np.float32)
            col = np.array(error_color(est.translation_cm, est.rotation_deg), np.uint8)
            handles[line_name] = scene.add_line_segments(
                line_name, seg, np.broadcast_to(col, (1, 2, 3)).copy(), thickness=3.0, thickness_units="screen")
        return h
    if not est.localized and q.R is not None:
        handles[label_name] = scene.add_label(label_name, f"{est.name}: not localized ({est.variant})",
                                              position=camera_center(q.R, q.t), font_screen_scale=0.8)
    return None


def remove_nodes(handles: dict[str, Any], names) -> None:
    """Remove the nodes ``names`` that exist."""
    for name in names:
        h = handles.pop(name, None)
        if h is not None:
            h.remove()
