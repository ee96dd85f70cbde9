"""NeRF ``transforms*.json``: Blender synthetic, instant-ngp and nerfstudio.

Files: ``transforms_train.json`` (+ ``transforms_test.json``; ``transforms_val.json`` is
added to the mapping frames only with ``use_val=True``) — the Blender layout — or a single
``transforms.json`` (instant-ngp / nerfstudio), with an optional ``transforms_test.json``
holding the queries. Without a test file, every ``test_every``-th frame (default 8, the
LLFF / 3DGS hold-out, starting at the first) in sorted name order is a query.

Frames: ``file_path`` relative to the json's folder, with or without extension (Blender
omits ``.png``); RGBA images are composited onto white (``read_image``).
``transform_matrix`` is an OpenGL camera-to-world (x right, y up, z back) and becomes an
OpenCV world-to-camera with ``geometry.opengl_c2w_to_w2c``. The world frame is the file's
(instant-ngp's own scale/offset at load and nerfstudio's ``applied_transform`` are not
applied: the poses are used as written).

Intrinsics (per-frame keys override the top-level ones): ``fl_x``/``fl_y`` or
``camera_angle_x``/``camera_angle_y`` (f = W / 2 / tan(angle / 2); fy = fx when neither
is given), ``cx``/``cy`` (default W/2, H/2), ``w``/``h`` (default: the image's size; an
image of another size scales the intrinsics by its size ratio). instant-ngp's and
nerfstudio's cx, cy are COLMAP's values (colmap2nerf / ns-process-data copy them) and both
cast rays through pixel centres at i + 0.5: they already are in the COLMAP convention and
are used without shift (checked on instant-ngp's fox: the raw transforms.json and the
canonical ngp_fox, undistorted from it, agree). Distortion: ``k1 k2 k3 k4 p1 p2``,
``camera_model`` OPENCV (k1 k2 p1 p2 k3; k4 must be 0) or OPENCV_FISHEYE (k1..k4;
instant-ngp's ``is_fisheye`` too), undistorted at load into the same-size PINHOLE camera
of ``undistort`` ("crop": no black border, "keep": same focal and centre).

Depth: nerfstudio's per-frame ``depth_file_path`` (16-bit, ``depth_unit_scale_factor``
scene units per value, default 1e-3).

Initial points: ``ply_file_path`` (nerfstudio's sparse_pc.ply) when present, read by
:func:`~gsplatloc.data.pointcloud.read_point_cloud`. Otherwise
``num_random_points`` (default 20000) uniform random points in the volume common to the
camera frusta: samples in the bounding box of the frusta (truncated at 1.5x the spread of
the camera centres) are kept when they lie in at least 80 % as many frusta as the
best-covered sample; a second pass samples the box of the first pass's survivors. For
cameras around an object this is a ball around it; for forward-facing cameras, the
shared view up to that depth. Colours are random; the seed is ``seed``.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Optional

import numpy as np

from ...errors import SceneError
from ...geometry import is_rotation, opengl_c2w_to_w2c, orthonormalize
from ..imageio import image_size
from ..pointcloud import read_point_cloud
from ..scene import Camera, Frame, Scene
from .common import (UNDISTORT_MODES, UndistortMode, check_choice, distorted_pinhole, first_duplicate, scene_folder,
                     split_every)

log = logging.getLogger(__name__)

EXTS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


def detect(path: Path) -> bool:
    path = Path(path)
    return (path / "transforms.json").is_file() or (path / "transforms_train.json").is_file()


def _load_json(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: unreadable ({e})") from None
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}:{e.lineno}: not valid JSON ({e.msg})") from None
    if not isinstance(d, dict) or not isinstance(d.get("frames"), list):
        raise SceneError(f"{path}: expected a JSON object with a 'frames' list")
    return d


def _resolve_image(base: Path, file_path: str, where: str) -> Path:
    p = base / file_path
    if p.is_file():
        return p
    for e in EXTS:
        q = p.with_name(p.name + e)
        if q.is_file():
            return q
    raise SceneError(f"{p}: image listed in {where} but absent")


def _num(d: dict, key: str, where: str) -> Optional[float]:
    if key not in d or d[key] is None:
        return None
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise SceneError(f"{where}: {key} is not a number ({d[key]!r})") from None
    if not math.isfinite(v):
        raise SceneError(f"{where}: {key} is not finite")
    return v


def _camera(meta: dict, fr: dict, W: int, H: int, undistort: str, where: str):
    """Native PINHOLE camera and Distortion for one frame (frame keys override meta)."""
    g = {**meta, **{k: v for k, v in fr.items() if k not in ("frames", "transform_matrix")}}
    w0 = _num(g, "w", where)
    h0 = _num(g, "h", where)
    w0 = W if w0 is None else w0
    h0 = H if h0 is None else h0
    fx = _num(g, "fl_x", where)
    fy = _num(g, "fl_y", where)
    ax = _num(g, "camera_angle_x", where)
    ay = _num(g, "camera_angle_y", where)
    if fx is None and ax is not None:
        fx = 0.5 * w0 / math.tan(0.5 * ax)
    if fy is None and ay is not None:
        fy = 0.5 * h0 / math.tan(0.5 * ay)
    if fx is None:
        fx = fy
    if fy is None:
        fy = fx
    if fx is None:
        raise SceneError(f"{where}: no focal length (fl_x / fl_y / camera_angle_x)")
    cx = _num(g, "cx", where)
    cy = _num(g, "cy", where)
    cx = 0.5 * w0 if cx is None else cx
    cy = 0.5 * h0 if cy is None else cy
    sx, sy = W / w0, H / h0
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise SceneError(f"{where}: image is {W}x{H} but w, h say {w0:g}x{h0:g} (not a uniform scale)")
    src = Camera(W, H, fx * sx, fy * sy, cx * sx, cy * sy)
    k = {n: (_num(g, n, where) or 0.0) for n in ("k1", "k2", "k3", "k4", "p1", "p2")}
    model = str(g.get("camera_model", "OPENCV_FISHEYE" if g.get("is_fisheye") else "OPENCV")).upper()
    if model in ("PINHOLE", "SIMPLE_PINHOLE"):
        return src, None
    if model in ("OPENCV_FISHEYE", "FISHEYE"):
        coeffs, fisheye = (k["k1"], k["k2"], k["k3"], k["k4"]), True
    elif model == "OPENCV":
        if k["k4"]:
            raise SceneError(f"{where}: k4 with camera_model OPENCV is not supported (OpenCV's model has no r^8 term)")
        coeffs, fisheye = (k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]), False
    else:
        raise SceneError(f"{where}: camera_model {model} is not supported (PINHOLE, OPENCV, OPENCV_FISHEYE)")
    if not any(coeffs):
        return src, None
    return distorted_pinhole(src, coeffs, undistort, fisheye)


def _frames(json_path: Path, undistort: str) -> tuple[list[Frame], dict]:
    """Frames of one transforms file and its top-level keys."""
    meta = _load_json(json_path)
    base = json_path.parent
    out = []
    for i, fr in enumerate(meta["frames"]):
        where = f"{json_path}: frames[{i}]"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise SceneError(f"{where}: needs file_path and transform_matrix")
        img = _resolve_image(base, str(fr["file_path"]), json_path.name)
        try:
            M = np.array(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{where}: transform_matrix is not a numeric matrix") from None
        if M.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(M)):
            raise SceneError(f"{where}: transform_matrix must be a finite 4x4 (or 3x4) matrix")
        if not is_rotation(M[:3, :3], 1e-2):
            raise SceneError(f"{where}: pose of {fr['file_path']} is not a rotation (R R^T != I or det != 1)")
        M = M.copy()
        M[:3, :3] = orthonormalize(M[:3, :3])
        R, t = opengl_c2w_to_w2c(M)
        W, H = image_size(img)
        native, dist = _camera(meta, fr, W, H, undistort, where)
        depth, dscale = None, 1000.0
        if fr.get("depth_file_path"):
            depth = base / str(fr["depth_file_path"])
            if not depth.is_file():
                raise SceneError(f"{depth}: depth listed in {json_path.name} but absent")
            f = _num(meta, "depth_unit_scale_factor", str(json_path)) or 1e-3
            dscale = 1.0 / f
        try:
            name = img.relative_to(base).as_posix()
        except ValueError:  # file_path outside the json's folder (../images/x.png)
            name = img.name
        out.append(Frame(name=name, image_path=img, camera=native, R=R, t=t, depth_path=depth,
                         depth_scale=dscale, native=native, distortion=dist))
    return out, meta


def _in_frusta(X: np.ndarray, frames: list[Frame], far: float) -> np.ndarray:
    """Number of frusta (depth in (0, far], inside the image) containing each point."""
    count = np.zeros(len(X), np.int32)
    for f in frames:
        Xc = np.einsum("nj,kj->nk", X, f.R) + f.t
        z = Xc[:, 2]
        ok = (z > 1e-6) & (z <= far)
        zs = np.where(ok, z, 1.0)
        u = f.camera.fx * Xc[:, 0] / zs + f.camera.cx
        v = f.camera.fy * Xc[:, 1] / zs + f.camera.cy
        count += ok & (u >= 0) & (u <= f.camera.width) & (v >= 0) & (v <= f.camera.height)
    return count


def random_points_in_frusta(frames: list[Frame], n: int, seed: int = 0, min_fraction: float = 0.8):
    """``n`` random points in the volume seen by nearly as many cameras as the best-seen point.

    Pass 1 samples the bounding box of the frusta (truncated at 1.5x the spread of the
    camera centres); a point is kept when it lies in at least ``min_fraction`` times as
    many frusta as the best-covered sample (the frusta's common volume: for cameras around
    an object, a ball around it; for forward-facing cameras, the shared view). Pass 2
    rejection-samples the box of pass 1's survivors. Returns points [n,3] and random
    colours [n,3] uint8.
    """
    rng = np.random.default_rng(seed)
    if not frames or n <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    cams = frames if len(frames) <= 64 else [frames[i] for i in np.linspace(0, len(frames) - 1, 64).round().astype(int)]
    C = np.array([f.center for f in cams])
    spread = float(np.linalg.norm(np.ptp(C, axis=0)))
    far = 1.5 * spread if spread > 1e-6 else 10.0
    corners = [C]
    for f in cams:
        c = f.camera
        uv = np.array([[0, 0], [c.width, 0], [0, c.height], [c.width, c.height]], dtype=np.float64)
        rays = np.stack([(uv[:, 0] - c.cx) / c.fx, (uv[:, 1] - c.cy) / c.fy, np.ones(4)], axis=1)
        corners.append(np.einsum("nj,jk->nk", rays * far - f.t, f.R))
    box = np.vstack(corners)
    lo, hi = box.min(axis=0), box.max(axis=0)
    X = rng.uniform(lo, hi, size=(200_000, 3))
    cnt = _in_frusta(X, cams, far)
    need = max(1, int(np.ceil(min_fraction * cnt.max())))
    keep = X[cnt >= need]
    if len(keep) >= 2:
        pad = 0.02 * (keep.max(axis=0) - keep.min(axis=0))
        lo, hi = keep.min(axis=0) - pad, keep.max(axis=0) + pad
    out, total = [], 0
    for _ in range(50):
        if total >= n:
            break
        X = rng.uniform(lo, hi, size=(max(2 * n, 20_000), 3))
        X = X[_in_frusta(X, cams, far) >= need]
        out.append(X)
        total += len(X)
    pts = np.concatenate(out)[:n] if out else np.zeros((0, 3))
    return pts, rng.integers(0, 256, size=(len(pts), 3), dtype=np.uint8)


def read(
    path: Path,
    test_every: int = 8,
    use_val: bool = False,
    undistort: UndistortMode = "crop",
    num_random_points: int = 20_000,
    seed: int = 0,
) -> Scene:
    """Read a NeRF-style scene (see the module docstring)."""
    check_choice("undistort", undistort, UNDISTORT_MODES)
    root = scene_folder(path)
    train_json, single = root / "transforms_train.json", root / "transforms.json"
    test_json, val_json = root / "transforms_test.json", root / "transforms_val.json"
    if train_json.is_file():
        main_json = train_json
    elif single.is_file():
        main_json = single
    else:
        raise SceneError(f"{root}: no transforms.json or transforms_train.json")
    mapping, meta_json = _frames(main_json, undistort)
    if use_val and val_json.is_file():
        mapping += _frames(val_json, undistort)[0]
    mapping.sort(key=lambda f: f.name)
    if test_json.is_file():
        queries = sorted(_frames(test_json, undistort)[0], key=lambda f: f.name)
        split = test_json.name
    elif test_every:
        mapping, queries = split_every(mapping, test_every)
        split = f"every {int(test_every)}-th frame of {main_json.name} (sorted by name)"
    else:
        queries, split = [], "none"
    if not mapping:
        raise SceneError(f"{main_json}: no mapping frames")
    dup = first_duplicate([f.name for f in mapping + queries])
    if dup is not None:
        raise SceneError(f"{root}: image {dup} appears in two transforms files")

    ply = meta_json.get("ply_file_path")
    if ply:
        ply_path = main_json.parent / str(ply)
        if not ply_path.is_file():
            raise SceneError(f"{ply_path}: ply_file_path in {main_json.name} but absent")
        points, colors = read_point_cloud(ply_path)
        source = f"ply_file_path {ply}"
    else:
        points, colors = random_points_in_frusta(mapping, int(num_random_points), seed)
        source = f"{len(points)} random points in the camera frusta (seed {seed})"
    return Scene(name=root.resolve().name, root=root, mapping=mapping, queries=queries, points=points,
                 colors=colors, units="unknown", format="nerf",
                 meta={"split": split, "points_source": source})
