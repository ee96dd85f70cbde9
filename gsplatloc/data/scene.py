"""The one scene representation every reader produces.

A :class:`Scene` holds mapping frames, query frames and an initial point cloud. A
:class:`Frame` holds an image path, a PINHOLE :class:`Camera` (COLMAP pixel convention:
the centre of the top-left pixel is (0.5, 0.5)), a world-to-camera pose and optionally
a depth path. Images load lazily, already undistorted and resized to ``frame.camera``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..errors import SceneError
from ..geometry import camera_center, check_rotation, intrinsics_matrix, resize_intrinsics, viewmat
from .imageio import read_image  # noqa: F401  (re-exported)

cv2.setNumThreads(1)


@dataclass(frozen=True)
class Camera:
    """PINHOLE intrinsics in pixels, COLMAP convention (top-left pixel centre at 0.5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        # plain Python numbers (numpy scalars would print as "np.float64(...)" in model files)
        for k in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, k, float(getattr(self, k)))
        for k in ("width", "height"):
            object.__setattr__(self, k, int(getattr(self, k)))
        vals = (self.fx, self.fy, self.cx, self.cy)
        if self.width <= 0 or self.height <= 0 or not all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise SceneError(
                f"invalid intrinsics: {self.width}x{self.height} fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}"
            )

    @property
    def K(self) -> np.ndarray:
        """[3,3] float64 calibration matrix."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to width x height (exact in this convention)."""
        K = resize_intrinsics(self.K, self.width, self.height, width, height)
        return Camera(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def with_max_side(self, max_side: Optional[int]) -> "Camera":
        """Resize so the longer side is at most ``max_side`` (None or larger: unchanged)."""
        if not max_side or max(self.width, self.height) <= max_side:
            return self
        s = max_side / max(self.width, self.height)
        return self.resized(max(1, round(self.width * s)), max(1, round(self.height * s)))

    @staticmethod
    def from_string(text: str, width: int, height: int) -> "Camera":
        """Parse ``fx,fy,cx,cy`` (the CLI's --intrinsics)."""
        try:
            fx, fy, cx, cy = (float(v) for v in text.split(","))
        except ValueError:
            raise SceneError(f"--intrinsics: expected fx,fy,cx,cy, got {text!r}") from None
        return Camera(width, height, fx, fy, cx, cy)


@dataclass(frozen=True)
class Distortion:
    """Lens distortion of the source image, removed at load.

    ``K`` [3,3] is the source calibration in the COLMAP convention; ``coeffs`` are
    OpenCV coefficients (k1, k2, p1, p2[, k3, ...]) or, with ``fisheye``, (k1..k4).
    """

    K: tuple
    coeffs: tuple
    fisheye: bool = False


@dataclass
class Frame:
    """One posed image. ``R`` [3,3], ``t`` [3]: world-to-camera, x_cam = R X + t."""

    name: str
    image_path: Path
    camera: Camera
    R: np.ndarray
    t: np.ndarray
    depth_path: Optional[Path] = None
    depth_scale: float = 1000.0  # raw depth value per scene unit (mm PNG: 1000, TUM: 5000)
    native: Optional[Camera] = None  # undistorted camera at the file's own resolution
    distortion: Optional[Distortion] = None
    # Calibration of the depth image when the depth sensor is not registered to the colour
    # camera (e.g. 7-Scenes): the depth camera is taken to share the colour camera's centre
    # and axes, and load_depth resamples the depth into ``native``. None: the depth image is
    # registered to the colour image (and shares ``distortion``).
    depth_calibration: Optional[Distortion] = None

    def __post_init__(self) -> None:
        self.image_path = Path(self.image_path)
        if self.depth_path is not None:
            self.depth_path = Path(self.depth_path)
        self.R = check_rotation(self.R, f"{self.name}")
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(self.t)):
            raise SceneError(f"{self.name}: translation is not finite")
        if self.native is None:
            self.native = self.camera

    # ---- geometry
    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    @property
    def viewmat(self) -> np.ndarray:
        """[4,4] world-to-camera."""
        return viewmat(self.R, self.t)

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.R, self.t)

    def with_max_side(self, max_side: Optional[int]) -> "Frame":
        return dataclasses.replace(self, camera=self.native.with_max_side(max_side))

    # ---- pixels
    def load_image(self) -> np.ndarray:
        """RGB uint8 [H,W,3] at ``self.camera`` size, undistorted."""
        img = read_image(self.image_path)
        if self.distortion is not None:
            img = undistort(img, self.distortion, self.native, cv2.INTER_LINEAR)
        elif (img.shape[1], img.shape[0]) != (self.native.width, self.native.height):
            raise SceneError(
                f"{self.image_path}: image is {img.shape[1]}x{img.shape[0]}, "
                f"camera says {self.native.width}x{self.native.height}"
            )
        return resize_to(img, self.camera, cv2.INTER_AREA)

    def load_depth(self) -> Optional[np.ndarray]:
        """Depth float32 [H,W] in scene units (0 = invalid) at ``self.camera`` size, or None."""
        if self.depth_path is None:
            return None
        raw = cv2.imread(str(self.depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise SceneError(f"{self.depth_path}: unreadable depth image (expected 16-bit single channel)")
        d = raw.astype(np.float32) / float(self.depth_scale)
        if raw.dtype == np.uint16:
            d[raw == 65535] = 0  # 16-bit saturation value: invalid (7-Scenes), never a depth
        d[~np.isfinite(d)] = 0
        if self.depth_calibration is not None:
            d = undistort(d, self.depth_calibration, self.native, cv2.INTER_NEAREST)
        elif self.distortion is not None:
            d = undistort(d, self.distortion, self.native, cv2.INTER_NEAREST)
        elif (d.shape[1], d.shape[0]) != (self.native.width, self.native.height):
            d = cv2.resize(d, (self.native.width, self.native.height), interpolation=cv2.INTER_NEAREST)
        return resize_to(d, self.camera, cv2.INTER_NEAREST)


@dataclass
class Scene:
    """Mapping frames, query frames (ground-truth poses, never used for mapping) and points."""

    name: str
    root: Path
    mapping: list[Frame]
    queries: list[Frame]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [P,3] float64
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))  # [P,3] uint8
    units: str = "unknown"
    format: str = "colmap"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)
        if len(self.points) != len(self.colors):
            raise SceneError(f"{self.root}: {len(self.points)} points but {len(self.colors)} colours")

    @property
    def frames(self) -> list[Frame]:
        return self.mapping + self.queries

    @property
    def has_depth(self) -> bool:
        return any(f.depth_path is not None for f in self.mapping)

    def with_max_side(self, max_side: Optional[int]) -> "Scene":
        """Same scene with images (and intrinsics) resized so the longer side <= max_side."""
        return dataclasses.replace(
            self,
            mapping=[f.with_max_side(max_side) for f in self.mapping],
            queries=[f.with_max_side(max_side) for f in self.queries],
        )

    def summary(self) -> str:
        cam = (self.mapping or self.queries)[0].camera if self.frames else None
        res = f"{cam.width}x{cam.height}" if cam else "-"
        return (
            f"{self.name} [{self.format}]: {len(self.mapping)} mapping / {len(self.queries)} query frames, "
            f"{len(self.points)} points, {res}, units {self.units}"
        )


# --------------------------------------------------------------------------- image helpers


def resize_to(img: np.ndarray, camera: Camera, interpolation: int) -> np.ndarray:
    """Resize an image to ``camera``'s size (no-op when it already matches)."""
    if (img.shape[1], img.shape[0]) == (camera.width, camera.height):
        return img
    return cv2.resize(img, (camera.width, camera.height), interpolation=interpolation)


_UNDISTORT_CACHE: dict = {}


def undistort(img: np.ndarray, dist: Distortion, camera: Camera, interpolation: int) -> np.ndarray:
    """Remove ``dist`` from ``img`` into the PINHOLE ``camera`` (same or other size)."""
    key = (dist, camera, img.shape[:2], interpolation)
    maps = _UNDISTORT_CACHE.get(key)
    if maps is None:
        # OpenCV's pixel convention has the top-left pixel centre at (0, 0): shift by 0.5.
        Ks = np.array(dist.K, dtype=np.float64).reshape(3, 3).copy()
        Ks[0, 2] -= 0.5
        Ks[1, 2] -= 0.5
        Kn = camera.K.copy()
        Kn[0, 2] -= 0.5
        Kn[1, 2] -= 0.5
        D = np.array(dist.coeffs, dtype=np.float64)
        size = (camera.width, camera.height)
        if dist.fisheye:
            maps = cv2.fisheye.initUndistortRectifyMap(Ks, D[:4], np.eye(3), Kn, size, cv2.CV_32FC1)
        else:
            maps = cv2.initUndistortRectifyMap(Ks, D, np.eye(3), Kn, size, cv2.CV_32FC1)
        if len(_UNDISTORT_CACHE) > 16:
            _UNDISTORT_CACHE.clear()
        _UNDISTORT_CACHE[key] = maps
    return cv2.remap(img, maps[0], maps[1], interpolation, borderMode=cv2.BORDER_CONSTANT)


def undistorted_camera(dist: Distortion, width: int, height: int, mode: str = "crop") -> Camera:
    """The PINHOLE camera that :func:`undistort` maps a ``width`` x ``height`` image into.

    ``mode="crop"``: same image size, new K chosen so that every output pixel has a source
    pixel (no black borders; ``cv2.getOptimalNewCameraMatrix`` with alpha=0, or
    ``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify`` with balance=0).
    ``mode="keep"``: same size, same focal lengths and principal point as the distorted
    calibration (output corners may be black where the lens gives no pixel).
    Both work in the COLMAP pixel convention (the 0.5 shift to OpenCV's is done here).
    """
    K = np.array(dist.K, dtype=np.float64).reshape(3, 3)
    if mode == "keep" or not np.any(np.asarray(dist.coeffs, dtype=np.float64)):
        return Camera(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    if mode != "crop":
        raise SceneError(f"unknown undistortion mode {mode!r} (choose crop or keep)")
    Kc = K.copy()
    Kc[0, 2] -= 0.5
    Kc[1, 2] -= 0.5
    D = np.array(dist.coeffs, dtype=np.float64)
    size = (int(width), int(height))
    if dist.fisheye:
        Kn = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(Kc, D[:4].reshape(4, 1), size, np.eye(3), balance=0.0)
    else:
        Kn, _ = cv2.getOptimalNewCameraMatrix(Kc, D, size, 0.0, size)
    if not np.all(np.isfinite(Kn)) or Kn[0, 0] <= 0 or Kn[1, 1] <= 0:
        raise SceneError(f"distortion {tuple(D)} gives no valid undistorted camera for {width}x{height}")
    return Camera(int(width), int(height), float(Kn[0, 0]), float(Kn[1, 1]), float(Kn[0, 2]) + 0.5, float(Kn[1, 2]) + 0.5)
