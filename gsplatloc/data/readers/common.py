"""Small pieces every scene reader shares: the scene folder check, option choices, query
splits, name lists, distorted cameras and empty point clouds."""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional, Sequence, TypeVar, get_args

import numpy as np

from ...errors import SceneError
from ..scene import Camera, Distortion, undistorted_camera

T = TypeVar("T")

UndistortMode = Literal["crop", "keep"]  # see :func:`~gsplatloc.data.scene.undistorted_camera`
UNDISTORT_MODES: tuple[str, ...] = get_args(UndistortMode)


def scene_folder(path) -> Path:
    """``path`` as a Path; one-line SceneError when it is not a folder."""
    root = Path(path)
    if not root.is_dir():
        raise SceneError(f"{root}: no such scene folder")
    return root


def check_choice(option: str, value, choices: Sequence[str]) -> None:
    """One-line SceneError unless ``value`` is one of ``choices`` (a Literal option)."""
    if value not in choices:
        raise SceneError(f"unknown {option} {value!r} (choose from {', '.join(choices)})")


def split_every(frames: Sequence[T], every: Optional[int], start: int = 0) -> tuple[list[T], list[T]]:
    """(mapping, queries): every ``every``-th of ``frames`` from index ``start`` is a query
    (order kept); ``every`` 0 / None: no queries."""
    k = int(every) if every else 0
    if not k:
        return list(frames), []
    queries = list(frames[int(start)::k])
    q = {id(f) for f in queries}
    return [f for f in frames if id(f) not in q], queries


def first_duplicate(names: Sequence[str]) -> Optional[str]:
    """The first name that occurs more than once, None when all are distinct."""
    seen: set[str] = set()
    for n in names:
        if n in seen:
            return n
        seen.add(n)
    return None


def read_name_list(path: Path) -> list[tuple[int, str]]:
    """(line number, name) of each non-blank, non-comment (#) line of a text file."""
    out = []
    for i, line in enumerate(Path(path).read_text(errors="replace").splitlines(), start=1):
        name = line.strip()
        if name and not name.startswith("#"):
            out.append((i, name))
    return out


def distorted_pinhole(src: Camera, coeffs: Sequence[float], undistort: str,
                      fisheye: bool = False) -> tuple[Camera, Distortion]:
    """(PINHOLE camera the image is undistorted into, Distortion of the source ``src``).

    coeffs: OpenCV distortion coefficients (k1 k2 p1 p2 [k3], or fisheye k1..k4).
    undistort: "crop" | "keep" (:func:`~gsplatloc.data.scene.undistorted_camera`).
    """
    dist = Distortion(K=tuple(src.K.ravel().tolist()), coeffs=tuple(float(c) for c in coeffs), fisheye=fisheye)
    return undistorted_camera(dist, src.width, src.height, undistort), dist


def no_points() -> tuple[np.ndarray, np.ndarray]:
    """An empty cloud: points [0,3] float64, colours [0,3] uint8."""
    return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)


def reconstruction_points(rec) -> tuple[np.ndarray, np.ndarray]:
    """points3D of a pycolmap Reconstruction by id: xyz [P,3] float64, rgb [P,3] uint8."""
    ids = sorted(rec.points3D)
    points = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    colors = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    return points, colors
