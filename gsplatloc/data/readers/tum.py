"""TUM RGB-D benchmark layout.

    SCENE/rgb.txt          ``timestamp filename`` (comments start with #)
    SCENE/depth.txt        ``timestamp filename`` (16-bit PNG, depth scale 5000 per metre)
    SCENE/groundtruth.txt  ``timestamp tx ty tz qx qy qz qw``: camera-to-world of the
                           colour camera's optical centre (OpenCV camera axes), metres

Association (TUM's associate.py rule): candidate rgb/depth pairs are those whose
timestamps differ by less than ``max_difference`` (0.02 s) after adding ``depth_offset``;
pairs are taken greedily by increasing difference, each timestamp used once. An rgb frame
with no depth partner is kept without depth. Ground truth: the nearest sample must lie
within ``max_difference`` (else the frame is dropped, as associate.py would); with
``interpolate=True`` (default) the pose is interpolated (linear position, slerp rotation)
between the two samples around the rgb timestamp when they are at most ``max_gt_gap``
(0.1 s) apart, else the nearest sample is used.

Intrinsics: TUM's published calibration for freiburg1/2/3, chosen from the folder name
(``freiburg1`` / ``fr1`` ..., this folder then its parents) or the ``camera`` option
("fr1", "fr2", "fr3", "ros"); ``intrinsics=(fx, fy, cx, cy[, d0..d4])`` overrides, in
TUM's convention. TUM's values use the integer pixel-centre convention: cx, cy are
shifted by +0.5 to the COLMAP convention. fr1 and fr2 have lens distortion (d0..d4 =
OpenCV k1 k2 p1 p2 k3), removed at load (depth is registered to the distorted colour
image, so it is undistorted the same way) into the PINHOLE camera of ``undistort``
("crop": no black border, "keep": same focal and centre). A folder name with no fr1/2/3
falls back to the ROS defaults TUM gives for uncalibrated use (525, 525, 319.5, 239.5),
with a warning.

Queries: the names in ``test.txt`` (rgb paths as in rgb.txt, or base names) if present,
else every ``test_every``-th associated frame starting at index ``test_offset``
(defaults 4 and 2: a 1-in-4 interleaved split, the one tum_fr3_cabinet uses).
``stride`` keeps every stride-th associated frame first (e.g. 10 for a 30 Hz sequence).

Initial points: mapping frames' depth back-projected (:func:`backproject_depth`).
"""
from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Literal, Optional, Sequence

import numpy as np

from ...errors import SceneError
from ...geometry import quat_to_rotmat
from ..scene import Camera, Distortion, Frame, Scene
from ..depth import backproject_depth
from .common import (UNDISTORT_MODES, UndistortMode, check_choice, distorted_pinhole, no_points, read_name_list,
                     scene_folder, split_every)

log = logging.getLogger(__name__)

# TUM RGB-D published RGB calibration (integer pixel-centre convention) and d0..d4.
CAMERAS = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
    "ros": ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
TumCamera = Literal["fr1", "fr2", "fr3", "ros"]
DEPTH_SCALE = 5000.0
_FR = re.compile(r"(?<![a-z])(?:freiburg|fr)_?([123])(?![0-9])", re.IGNORECASE)


def detect(path: Path) -> bool:
    path = Path(path)
    return (path / "rgb.txt").is_file() and (path / "groundtruth.txt").is_file()


def camera_from_name(path: Path) -> Optional[str]:
    """'fr1' / 'fr2' / 'fr3' from the folder name or its parents' names, else None."""
    p = Path(path).resolve()
    for part in [p, *p.parents]:
        m = _FR.search(part.name)
        if m:
            return f"fr{m.group(1)}"
    return None


def read_list(path: Path, ncols: int) -> list[tuple[int, list[str]]]:
    """(line number, fields) of a TUM text file; comments and blank lines skipped."""
    out = []
    for i, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tok = s.replace(",", " ").split()
        if len(tok) < ncols:
            raise SceneError(f"{path}:{i}: malformed line (expected {ncols} fields, got {len(tok)})")
        out.append((i, tok))
    return out


def _stamps(path: Path, rows) -> np.ndarray:
    try:
        return np.array([float(tok[0]) for _, tok in rows], dtype=np.float64)
    except ValueError:
        bad = next(i for i, tok in rows if not _is_float(tok[0]))
        raise SceneError(f"{path}:{bad}: malformed timestamp") from None


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def associate(a: np.ndarray, b: np.ndarray, max_difference: float, offset: float = 0.0) -> list[tuple[int, int]]:
    """associate.py's rule: greedy by |a - (b + offset)| < max_difference, one use each."""
    if len(a) == 0 or len(b) == 0:
        return []
    order = np.argsort(b)
    bs = b[order] + offset
    cand = []
    for i, ta in enumerate(a):
        lo = np.searchsorted(bs, ta - max_difference, side="left")
        hi = np.searchsorted(bs, ta + max_difference, side="right")
        for j in range(lo, hi):
            d = abs(ta - bs[j])
            if d < max_difference:
                cand.append((d, i, int(order[j])))
    cand.sort()
    used_a, used_b, out = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    return sorted(out)


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    return (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Timestamps [N], positions [N,3], quaternions (w,x,y,z) [N,4] (sorted by time)."""
    rows = read_list(path, 8)
    ts, pos, quat = [], [], []
    for i, tok in rows:
        try:
            v = [float(x) for x in tok[:8]]
        except ValueError:
            raise SceneError(f"{path}:{i}: malformed line (expected 't tx ty tz qx qy qz qw')") from None
        q = np.array([v[7], v[4], v[5], v[6]])
        n = np.linalg.norm(q)
        if not np.all(np.isfinite(v)) or abs(n - 1.0) > 1e-2:
            raise SceneError(f"{path}:{i}: pose is not a rotation (quaternion norm {n:.4g}, expected 1)")
        ts.append(v[0])
        pos.append(v[1:4])
        quat.append(q / n)
    if not ts:
        raise SceneError(f"{path}: no poses")
    ts, pos, quat = np.array(ts), np.array(pos), np.array(quat)
    o = np.argsort(ts, kind="stable")
    return ts[o], pos[o], quat[o]


def pose_at(t: float, ts, pos, quat, max_difference: float, interpolate: bool, max_gt_gap: float):
    """c2w (position, quaternion) at time t, or None when no sample is within max_difference."""
    j = int(np.searchsorted(ts, t))
    near = [k for k in (j - 1, j) if 0 <= k < len(ts)]
    k = min(near, key=lambda k: abs(ts[k] - t))
    if abs(ts[k] - t) >= max_difference:
        return None
    if interpolate and 0 < j < len(ts) and ts[j] - ts[j - 1] <= max_gt_gap and ts[j] > ts[j - 1]:
        s = (t - ts[j - 1]) / (ts[j] - ts[j - 1])
        return (1 - s) * pos[j - 1] + s * pos[j], _slerp(quat[j - 1], quat[j], s)
    return pos[k], quat[k]


def read(
    path: Path,
    camera: Optional[TumCamera] = None,
    intrinsics: Optional[Sequence[float]] = None,
    max_difference: float = 0.02,
    depth_offset: float = 0.0,
    interpolate: bool = True,
    max_gt_gap: float = 0.1,
    test_every: int = 4,
    test_offset: int = 2,
    stride: int = 1,
    undistort: UndistortMode = "crop",
    depth_scale: float = DEPTH_SCALE,
    use_depth: bool = True,
    width: int = 640,
    height: int = 480,
) -> Scene:
    """Read a TUM RGB-D sequence (see the module docstring for every rule and default).

    camera: "fr1" | "fr2" | "fr3" | "ros" (any case, "freiburg1" ... too); None: from the
        folder name.
    """
    check_choice("undistort", undistort, UNDISTORT_MODES)
    if camera is not None and _camera_name(camera) not in CAMERAS:
        raise SceneError(f"unknown TUM camera {camera!r} (choose {', '.join(CAMERAS)})")
    root = scene_folder(path)
    for f in ("rgb.txt", "groundtruth.txt"):
        if not (root / f).is_file():
            raise SceneError(f"{root / f}: missing (a TUM RGB-D sequence has rgb.txt and groundtruth.txt)")
    native, dist, cam_source = _camera(root, camera, intrinsics, int(width), int(height), undistort)
    frames, dropped = _associated_frames(root, native, dist, depth_scale, max_difference, depth_offset,
                                         interpolate, max_gt_gap, use_depth)
    frames = frames[:: max(1, int(stride))]
    qids, split = _query_ids(root / "test.txt", frames, test_every, test_offset)
    mapping = [f for f in frames if id(f) not in qids]
    queries = [f for f in frames if id(f) in qids]
    if not mapping:
        raise SceneError(f"{root}: no mapping frames after the query split")
    points, colors = backproject_depth(mapping) if use_depth else no_points()
    return Scene(
        name=root.resolve().name, root=root, mapping=mapping, queries=queries, points=points, colors=colors,
        units="metres", format="tum",
        meta={"intrinsics": cam_source, "split": split, "associated": len(frames), "dropped_no_gt": dropped,
              "points_source": "depth back-projection" if len(points) else "none"},
    )


def _camera_name(camera: str) -> str:
    """'fr1' for 'FR1', 'freiburg1', ...: the key of CAMERAS a ``camera`` option means."""
    return camera.lower().replace("freiburg", "fr")


def _camera(root: Path, camera: Optional[str], intrinsics: Optional[Sequence[float]], width: int, height: int,
            undistort: str) -> tuple[Camera, Optional[Distortion], str]:
    """(native PINHOLE camera, Distortion or None, where the intrinsics came from)."""
    if intrinsics is not None:
        vals = [float(v) for v in intrinsics]
        if len(vals) not in (4, 9):
            raise SceneError(f"intrinsics: expected fx,fy,cx,cy[,d0..d4], got {len(vals)} values")
        k4, dcoef = tuple(vals[:4]), tuple(vals[4:]) or (0.0,) * 5
        cam_source = "given"
    else:
        name = _camera_name(camera) if camera else camera_from_name(root)
        if name is None:
            log.warning("%s: no freiburg1/2/3 in the folder name: using the ROS default intrinsics", root)
            name, cam_source = "ros", "ROS default (folder name has no fr1/fr2/fr3)"
        else:
            cam_source = name
        k4, dcoef = CAMERAS[name]
    fx, fy, cx, cy = k4
    src = Camera(width, height, fx, fy, cx + 0.5, cy + 0.5)  # TUM's integer pixel centres -> COLMAP's
    if not any(dcoef):
        return src, None, cam_source
    return (*distorted_pinhole(src, dcoef, undistort), cam_source)


def _associated_frames(root: Path, native: Camera, dist: Optional[Distortion], depth_scale: float,
                       max_difference: float, depth_offset: float, interpolate: bool, max_gt_gap: float,
                       use_depth: bool) -> tuple[list[Frame], int]:
    """(frames of the rgb images with ground truth, in time order; the number dropped for
    lack of it), each with the depth image associated to it (if any)."""
    rgb_path, depth_path = root / "rgb.txt", root / "depth.txt"
    rgb_rows = read_list(rgb_path, 2)
    rgb_t = _stamps(rgb_path, rgb_rows)
    if use_depth and depth_path.is_file():
        depth_rows = read_list(depth_path, 2)
        pairs = dict(associate(rgb_t, _stamps(depth_path, depth_rows), max_difference, depth_offset))
    else:
        depth_rows, pairs = [], {}
    ts, pos, quat = read_groundtruth(root / "groundtruth.txt")
    frames, dropped = [], 0
    for i in np.argsort(rgb_t, kind="stable"):
        line, tok = rgb_rows[i]
        pose = pose_at(rgb_t[i], ts, pos, quat, max_difference, interpolate, max_gt_gap)
        if pose is None:
            dropped += 1
            continue
        img = root / tok[1]
        if not img.is_file():
            raise SceneError(f"{img}: image listed in rgb.txt (line {line}) but absent")
        dpath = None
        if i in pairs:
            dline, dtok = depth_rows[pairs[i]]
            dpath = root / dtok[1]
            if not dpath.is_file():
                raise SceneError(f"{dpath}: depth listed in depth.txt (line {dline}) but absent")
        C, q = pose
        R = quat_to_rotmat(q).T  # groundtruth.txt holds the camera-to-world rotation
        frames.append(Frame(name=tok[1], image_path=img, camera=native, R=R, t=-R @ C, depth_path=dpath,
                            depth_scale=depth_scale, native=native, distortion=dist))
    if dropped:
        log.info("%s: %d rgb frames without ground truth within %.3f s dropped", root, dropped, max_difference)
    if not frames:
        raise SceneError(f"{root}: no rgb frame has ground truth within {max_difference} s")
    return frames, dropped


def _query_ids(test: Path, frames: list[Frame], test_every: int, test_offset: int) -> tuple[set[int], str]:
    """(ids of the query frames, split description): the frames ``test`` names (rgb
    paths or base names) when it exists, else every ``test_every``-th from ``test_offset``."""
    if not test.is_file():
        k = int(test_every) if test_every else 0
        queries = split_every(frames, k, int(test_offset))[1]
        return {id(f) for f in queries}, (f"every {k}-th frame from index {test_offset}" if k else "none")
    by = {}
    for f in frames:
        by[f.name] = f
        by.setdefault(Path(f.name).name, f)
    qids = set()
    for i, n in read_name_list(test):
        if n not in by:
            raise SceneError(f"{test}:{i}: {n} is not an associated rgb frame")
        qids.add(id(by[n]))
    return qids, "test.txt"
