"""Cambridge Landmarks (PoseNet): dataset_train.txt / dataset_test.txt + reconstruction.nvm.

    SCENE/dataset_train.txt   3 header lines, then ``image X Y Z W P Q R``: camera centre
    SCENE/dataset_test.txt    (X, Y, Z) and world-to-camera quaternion (W, P, Q, R) = (w, x, y, z)
    SCENE/reconstruction.nvm  VisualSFM NVM_V3: intrinsics and the initial points
    SCENE/seqN/frameXXXXX.png

Poses: R = R(q), t = -R C (camera centre C), OpenCV camera axes, metres.

Intrinsics: the NVM holds one focal length per image (``file focal qw qx qy qz cx cy cz
radial 0``); the principal point is the image centre, (W/2, H/2) in the COLMAP
convention. NVM image names are matched to the dataset's by path without extension (the
NVM lists ``seq1/frame00001.jpg`` for the dataset's ``.png``). The NVM focal refers to
the images the NVM was built on (the dataset's 1920x1080 frames). The reader compares
the NVM's measurements (pixels relative to the image centre) with the size of the images
it finds: if they fit, the focal is used as is; if they overflow the images (e.g. frames
resized for PoseNet), the NVM size is taken as 1920x1080 and the focal scaled by
W / 1920 (``nvm_image_size=(w, h)`` sets it explicitly). Images missing from the NVM get
the median focal (logged, listed in ``meta``).

Radial distortion: NVM's single coefficient k acts on the measured (distorted) point in
normalised coordinates: x_u = x_d (1 + k |x_d|^2). With ``undistort=True`` (default)
each image is undistorted at load with the series inverse x_d = x_u (1 - k r^2 + 3 k^2
r^4 - 12 k^3 r^6) (OpenCV k1 = -k, k2 = 3k^2, k3 = -12k^3; exact to < 0.01 px for
Cambridge's |k| r^2 < 0.05) into the same-size PINHOLE camera of ``undistort_mode``
("crop": no black border, "keep": same focal and centre). ``undistort=False`` ignores it
(as PoseNet-style pipelines do).

Points: the NVM's points (xyz, rgb), keeping those measured in at least
``min_mapping_views`` (default 2) mapping images, so that query images contribute no
structure (the NVM was built from train and test images together).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ...errors import SceneError
from ...geometry import quat_to_rotmat
from ..imageio import image_size
from ..scene import Camera, Distortion, Frame, Scene
from .common import (UNDISTORT_MODES, UndistortMode, check_choice, distorted_pinhole, first_duplicate, no_points,
                     scene_folder)

log = logging.getLogger(__name__)

SPLITS = ("dataset_train.txt", "dataset_test.txt")
NVM_SIZE = (1920, 1080)


def detect(path: Path) -> bool:
    path = Path(path)
    return any((path / s).is_file() for s in SPLITS)


def _key(name: str) -> str:
    """Match NVM and dataset names: forward slashes, no leading ./, no extension."""
    n = name.replace("\\", "/")
    while n.startswith("./"):
        n = n[2:]
    p = Path(n)
    return str(p.with_suffix("")) if p.suffix else n


def quat_rotation(q: np.ndarray, where: str) -> np.ndarray:
    """(w, x, y, z) near-unit quaternion -> rotation; one-line error otherwise."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.all(np.isfinite(q)) or abs(n - 1.0) > 1e-2:
        raise SceneError(f"{where}: pose is not a rotation (quaternion {q.tolist()} has norm {n:.4g}, expected 1)")
    return quat_to_rotmat(q)


def read_split(path: Path) -> list[tuple[int, str, np.ndarray, np.ndarray]]:
    """(line number, image name, R, t) for each pose line of a dataset_*.txt file."""
    out = []
    lines = path.read_text(errors="replace").splitlines()
    for i, line in enumerate(lines[3:], start=4):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 8:
            raise SceneError(f"{path}:{i}: malformed line (expected 'image X Y Z W P Q R', got {len(tok)} fields)")
        try:
            vals = np.array([float(v) for v in tok[1:]])
        except ValueError:
            raise SceneError(f"{path}:{i}: malformed line (non-numeric pose)") from None
        C = vals[:3]
        if not np.all(np.isfinite(C)):
            raise SceneError(f"{path}:{i}: camera centre is not finite")
        R = quat_rotation(vals[3:], f"{path}:{i}")
        out.append((i, tok[0], R, -R @ C))
    return out


class NVM:
    """The first model of an NVM_V3 file: cameras by name key and points with measurements."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.focal: dict[str, float] = {}
        self.radial: dict[str, float] = {}
        self.center: dict[str, np.ndarray] = {}
        self.names: list[str] = []  # camera index -> key
        try:
            text = self.path.read_text(errors="replace")
        except OSError as e:
            raise SceneError(f"{self.path}: unreadable ({e.strerror})") from None
        lines = text.splitlines()
        if not lines or not lines[0].startswith("NVM_V3"):
            raise SceneError(f"{self.path}:1: not an NVM_V3 file")
        self._lines = iter(enumerate(lines[1:], start=2))
        ncam = self._parse_cameras()
        rows = self._point_rows()
        if not self._parse_points_fast(rows):
            self._parse_points_slow(rows)
        del self._lines
        if len(self.meas_cam) and (self.meas_cam.min() < 0 or self.meas_cam.max() >= ncam):
            raise SceneError(f"{self.path}: a point measurement refers to a camera index outside 0..{ncam - 1}")

    def _next_data(self) -> tuple[Optional[int], Optional[str]]:
        """(line number, stripped text) of the next non-blank, non-comment line, or (None, None)."""
        for i, line in self._lines:
            s = line.strip()
            if s and not s.startswith("#"):
                return i, s
        return None, None

    def _parse_cameras(self) -> int:
        """Read the camera count and lines into focal / radial / center / names; returns the count."""
        i, s = self._next_data()
        try:
            ncam = int(s)
        except (TypeError, ValueError):
            raise SceneError(f"{self.path}:{i}: expected the number of cameras") from None
        for _ in range(ncam):
            i, s = self._next_data()
            if s is None:
                raise SceneError(f"{self.path}: ends before its {ncam} cameras")
            tok = s.split()
            try:
                if len(tok) < 10:
                    raise ValueError
                f, qw, qx, qy, qz, cx, cy, cz, k = (float(v) for v in tok[1:10])
            except ValueError:
                raise SceneError(f"{self.path}:{i}: malformed camera line (expected 'file focal qw qx qy qz cx cy cz radial 0')") from None
            if not np.isfinite(f) or f <= 0:
                raise SceneError(f"{self.path}:{i}: focal length {f} is not positive")
            key = _key(tok[0])
            self.names.append(key)
            self.focal[key], self.radial[key] = f, k
            self.center[key] = np.array([cx, cy, cz])
        return ncam

    def _point_rows(self) -> list[tuple[int, str]]:
        """(line number, text) of each point line (the count line first; none if absent)."""
        i, s = self._next_data()
        npts = 0
        if s is not None:
            try:
                npts = int(s.split()[0])
            except ValueError:
                raise SceneError(f"{self.path}:{i}: expected the number of points") from None
        rows = []
        for _ in range(npts):
            i, line = self._next_data()
            if line is None:
                raise SceneError(f"{self.path}: ends before its {npts} points")
            rows.append((i, line))
        return rows

    def _set_points(self, xyz, rgb, cam, pt, uv) -> None:
        self.xyz, self.rgb = xyz, rgb
        self.meas_cam, self.meas_pt, self.meas_uv = cam, pt, uv

    def _parse_points_fast(self, rows) -> bool:
        """All point lines at once (numpy); False when anything does not add up."""
        n = len(rows)
        if n == 0:
            self._set_points(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64),
                             np.zeros(0, np.int64), np.zeros((0, 2)))
            return True
        toks = [line.split() for _, line in rows]
        line_start = np.cumsum([0] + [len(t) for t in toks[:-1]])
        try:
            arr = np.array([v for t in toks for v in t], dtype=np.float64)
        except ValueError:
            return False
        starts = np.zeros(n, np.int64)
        nm = np.zeros(n, np.int64)
        pos = 0
        for k in range(n):  # record k: x y z r g b nm (img feat u v)*nm
            if pos + 7 > len(arr):
                return False
            m = arr[pos + 6]
            if m < 0 or m != int(m):
                return False
            starts[k], nm[k] = pos, int(m)
            pos += 7 + 4 * int(m)
        if pos != len(arr) or not np.array_equal(starts, line_start):  # one record per line
            return False
        head = arr[starts[:, None] + np.arange(6)]
        if not np.all(np.isfinite(head)):
            return False
        idx = np.repeat(starts + 7, nm) + 4 * (np.arange(nm.sum()) - np.repeat(np.cumsum(nm) - nm, nm))
        meas = arr[idx[:, None] + np.arange(4)] if len(idx) else np.zeros((0, 4))
        self._set_points(head[:, :3], np.clip(head[:, 3:6], 0, 255).astype(np.uint8), meas[:, 0].astype(np.int64),
                         np.repeat(np.arange(n), nm), meas[:, 2:4])
        return True

    def _parse_points_slow(self, rows) -> None:
        """Line by line, to name the malformed line."""
        xyz = np.zeros((len(rows), 3))
        rgb = np.zeros((len(rows), 3), np.uint8)
        cams, pts, uvs = [], [], []
        for p, (i, line) in enumerate(rows):
            tok = line.split()
            try:
                xyz[p] = [float(v) for v in tok[:3]]
                rgb[p] = np.clip([int(float(v)) for v in tok[3:6]], 0, 255)
                nm = int(tok[6])
                if len(tok) != 7 + 4 * nm:
                    raise ValueError
                m = np.array(tok[7:], dtype=np.float64).reshape(nm, 4)
            except (ValueError, IndexError):
                raise SceneError(f"{self.path}:{i}: malformed point line (expected 'x y z r g b n (img feat u v)*n')") from None
            cams.append(m[:, 0].astype(np.int64))
            pts.append(np.full(nm, p, np.int64))
            uvs.append(m[:, 2:4])
        self._set_points(xyz, rgb, np.concatenate(cams), np.concatenate(pts), np.concatenate(uvs))


def read(
    path: Path,
    nvm: str = "reconstruction.nvm",
    nvm_image_size: Optional[Sequence[int]] = None,
    undistort: bool = True,
    undistort_mode: UndistortMode = "crop",
    min_mapping_views: int = 2,
    focal: Optional[float] = None,
) -> Scene:
    """Read a Cambridge Landmarks scene (see the module docstring for the conventions)."""
    check_choice("undistort_mode", undistort_mode, UNDISTORT_MODES)
    root = scene_folder(path)
    splits = {s: root / s for s in SPLITS if (root / s).is_file()}
    if not splits:
        raise SceneError(f"{root}: no dataset_train.txt / dataset_test.txt")
    nvm_path = root / nvm
    model = NVM(nvm_path) if nvm_path.is_file() else None
    if model is None and focal is None:
        raise SceneError(f"{nvm_path}: missing (it gives the intrinsics; pass focal= to read without it)")
    entries = {s: read_split(p) for s, p in splits.items()}
    sizes = _image_sizes(root, entries)
    scale, size_note = _nvm_scale(model, nvm_path, next(iter(sizes.values())), nvm_image_size)
    cams = _Intrinsics(root, sizes, model, focal, scale, undistort, undistort_mode)

    def frames_of(split: str) -> list[Frame]:
        out = []
        for i, name, R, t in entries.get(split, []):
            native, dist = cams.camera(name, f"{splits[split]}:{i}")
            out.append(Frame(name=name, image_path=root / name, camera=native, R=R, t=t, native=native, distortion=dist))
        return out

    mapping = frames_of("dataset_train.txt")
    queries = frames_of("dataset_test.txt")
    if not mapping:
        raise SceneError(f"{root}: no mapping frames (dataset_train.txt is missing or empty)")
    dup = first_duplicate([f.name for f in mapping + queries])
    if dup is not None:
        raise SceneError(f"{root}: image {dup} is listed twice (train and test?)")
    meta = {"intrinsics": size_note + (f"; scale {scale:.4g}" if scale != 1.0 else ""),
            "radial": "undistorted at load" if undistort else "ignored"}
    if cams.fallback:
        log.warning("%s: %d images not in the NVM use the median focal", root, len(cams.fallback))
        meta["median_focal_for"] = cams.fallback
    points, colors = _mapping_points(model, mapping, int(min_mapping_views), nvm, meta)
    return Scene(name=root.resolve().name, root=root, mapping=mapping, queries=queries, points=points,
                 colors=colors, units="metres", format="cambridge", meta=meta)


def _image_sizes(root: Path, entries: dict) -> dict[str, tuple[int, int]]:
    """(width, height) of every image the splits list; one-line error for a missing one."""
    sizes: dict[str, tuple[int, int]] = {}
    for s, rows in entries.items():
        for i, name, _, _ in rows:
            img = root / name
            if not img.is_file():
                raise SceneError(f"{img}: image listed in {s} (line {i}) but absent")
            sizes[name] = image_size(img)
    return sizes


def _nvm_scale(model: Optional[NVM], nvm_path: Path, size: tuple[int, int],
               nvm_image_size: Optional[Sequence[int]]) -> tuple[float, str]:
    """(scale, note): NVM focal -> these ``size`` (W0, H0) images, image width / width the
    NVM was built on (see the module docstring)."""
    W0, H0 = size
    if nvm_image_size is not None:
        wn, hn = (int(v) for v in nvm_image_size)
        return W0 / wn, f"nvm_image_size {wn}x{hn} given"
    if model is None or not len(model.meas_uv):
        return 1.0, "NVM focal used as is"
    ext = np.abs(model.meas_uv).max(axis=0)
    if not (ext[0] > 0.5 * W0 * 1.02 or ext[1] > 0.5 * H0 * 1.02):
        return 1.0, "NVM focal used as is"
    wn, hn = NVM_SIZE
    if ext[0] > 0.5 * wn * 1.02 or ext[1] > 0.5 * hn * 1.02 or abs(W0 / H0 - wn / hn) > 0.01:
        raise SceneError(
            f"{nvm_path}: measurements reach +-{ext[0]:.0f} x {ext[1]:.0f} px, beyond the {W0}x{H0} images: "
            "pass nvm_image_size=(w, h) of the images the NVM was built on"
        )
    return W0 / wn, f"measurements exceed {W0}x{H0}: NVM size taken as {wn}x{hn}"


class _Intrinsics:
    """Per-image cameras of a Cambridge scene: the NVM focal (scaled) or ``focal``, the
    median NVM focal for images the NVM lacks (listed in ``fallback``)."""

    def __init__(self, root: Path, sizes: dict, model: Optional[NVM], focal: Optional[float], scale: float,
                 undistort: bool, undistort_mode: str):
        self.root, self.sizes, self.model, self.focal, self.scale = root, sizes, model, focal, scale
        self.undistort, self.undistort_mode = undistort, undistort_mode
        self.size0 = next(iter(sizes.values()))
        self.med_focal = float(np.median(list(model.focal.values()))) if model is not None and model.focal else None
        self.fallback: list[str] = []

    def camera(self, name: str, where: str) -> tuple[Camera, Optional[Distortion]]:
        """(native PINHOLE camera, Distortion or None) of image ``name``."""
        W, H = self.sizes[name]
        if (W, H) != self.size0:
            raise SceneError(f"{self.root / name}: image is {W}x{H}, others are {self.size0[0]}x{self.size0[1]}")
        key = _key(name)
        if self.focal is not None:
            f, k = float(self.focal), 0.0
        elif key in self.model.focal:
            f, k = self.model.focal[key] * self.scale, self.model.radial[key]
        else:
            self.fallback.append(name)
            f, k = self.med_focal * self.scale, 0.0
        src = Camera(W, H, f, f, W / 2.0, H / 2.0)
        if not self.undistort or k == 0.0:
            return src, None
        if abs(k) * 0.25 * (W * W + H * H) / (f * f) > 0.5:
            raise SceneError(f"{where}: radial distortion {k} is implausible for focal {f:.1f} (NVM uses normalised coordinates)")
        return distorted_pinhole(src, (-k, 3 * k * k, 0.0, 0.0, -12 * k ** 3), self.undistort_mode)


def _mapping_points(model: Optional[NVM], mapping: list[Frame], min_mapping_views: int, nvm: str,
                    meta: dict) -> tuple[np.ndarray, np.ndarray]:
    """The NVM points measured in at least ``min_mapping_views`` mapping images: xyz [P,3],
    rgb [P,3] uint8 (all points when no measurement names a mapping image). Adds
    ``points_source`` (and ``nvm_center_median_diff``) to ``meta``."""
    if model is None or not len(model.xyz):
        meta["points_source"] = "none"
        return no_points()
    mkeys = {_key(f.name) for f in mapping}
    is_map = np.array([k in mkeys for k in model.names], dtype=bool)
    nmap = np.bincount(model.meas_pt[is_map[model.meas_cam]], minlength=len(model.xyz)) if len(model.meas_cam) else None
    keep = nmap >= min_mapping_views if nmap is not None and is_map.any() else np.ones(len(model.xyz), bool)
    meta["points_source"] = f"{nvm}: {int(keep.sum())} of {len(keep)} points (>= {min_mapping_views} mapping views)"
    # Sanity: the NVM's camera centres should be the dataset's (same reconstruction).
    d = [np.linalg.norm(model.center[_key(f.name)] - f.center) for f in mapping if _key(f.name) in model.center]
    if d:
        meta["nvm_center_median_diff"] = float(np.median(d))
    return model.xyz[keep], model.rgb[keep]
