"""Canonical COLMAP scene (docs/formats.md).

    SCENE/images/<name>        image files, names as in the model
    SCENE/sparse/0/            COLMAP model, text or binary (read with pycolmap);
                               ``SCENE/sparse/`` holding the model directly works too
    SCENE/test.txt             query names, one per line (absent: no queries, unless
                               ``test_every`` is given)
    SCENE/depths/<stem>.png    optional 16-bit depth, millimetres (depth_scale 1000), 0 = invalid
    SCENE/scene.json           optional {"name", "units", ...}

Cameras: PINHOLE and SIMPLE_PINHOLE are used as they are. Every other model OpenCV can
represent (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV, OPENCV_FISHEYE,
SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE) is undistorted at load: ``Frame.distortion`` keeps
the source calibration and ``Frame.native`` is a PINHOLE camera of the same size chosen by
:func:`~gsplatloc.data.scene.undistorted_camera`: by default (``undistort="crop"``) the
widest view with no black border (OpenCV's optimal new camera matrix, alpha 0; for barrel
distortion a shorter focal than the source, for pincushion a longer one), so that mapping
never sees invalid pixels; ``undistort="keep"`` keeps the source focal lengths and
principal point (pincushion then leaves black borders, barrel loses the periphery). The COLMAP pixel convention (top-left
pixel centre at (0.5, 0.5)) holds throughout; the shift to OpenCV's is inside
``undistort``.

Points: points3D (xyz, rgb) are the initial cloud. With no points3D but ``depths/``, the
mapping frames' depth is back-projected (:func:`~gsplatloc.data.depth.backproject_depth`).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

import numpy as np

from ...errors import SceneError
from ...geometry import is_rotation, orthonormalize
from ..scene import Camera, Distortion, Frame, Scene
from ..depth import backproject_depth
from .common import (UNDISTORT_MODES, UndistortMode, check_choice, distorted_pinhole, no_points, read_name_list,
                     reconstruction_points, scene_folder, split_every)

log = logging.getLogger(__name__)

MODEL_FILES = ("cameras", "images")

# COLMAP model -> (number of params, how to build (fx, fy, cx, cy), OpenCV coeffs, fisheye)
_PINHOLE_LIKE = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
}
_DISTORTED = {
    # name: (num params, fisheye)
    "SIMPLE_RADIAL": (4, False),
    "RADIAL": (5, False),
    "OPENCV": (8, False),
    "FULL_OPENCV": (12, False),
    "OPENCV_FISHEYE": (8, True),
    "SIMPLE_RADIAL_FISHEYE": (4, True),
    "RADIAL_FISHEYE": (5, True),
}


# --------------------------------------------------------------------------- detection


def model_dir(root: Path) -> Optional[Path]:
    """``root/sparse/0`` or ``root/sparse`` when it holds a COLMAP model, else None."""
    for d in (root / "sparse" / "0", root / "sparse"):
        if all((d / f"{n}.txt").is_file() or (d / f"{n}.bin").is_file() for n in MODEL_FILES):
            return d
    return None


def detect(path: Path) -> bool:
    path = Path(path)
    return model_dir(path) is not None and (path / "images").is_dir()


# --------------------------------------------------------------------------- cameras


def camera_to_pinhole(model: str, width: int, height: int, params, undistort: UndistortMode = "crop",
                      where: str = "camera") -> tuple[Camera, Optional[Distortion]]:
    """A COLMAP camera (model name, size, params) -> (PINHOLE native camera, Distortion or None)."""
    p = [float(v) for v in params]
    width, height = int(width), int(height)
    if model in _PINHOLE_LIKE:
        if len(p) != _PINHOLE_LIKE[model]:
            raise SceneError(f"{where}: {model} needs {_PINHOLE_LIKE[model]} parameters, got {len(p)}")
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if model == "SIMPLE_PINHOLE" else p
        return Camera(width, height, fx, fy, cx, cy), None
    if model not in _DISTORTED:
        raise SceneError(
            f"{where}: camera model {model} is not supported (supported: "
            f"{', '.join([*_PINHOLE_LIKE, *_DISTORTED])}); undistort it with `colmap image_undistorter`"
        )
    n, fisheye = _DISTORTED[model]
    if len(p) != n:
        raise SceneError(f"{where}: {model} needs {n} parameters, got {len(p)}")
    if model in ("SIMPLE_RADIAL", "SIMPLE_RADIAL_FISHEYE"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        coeffs = (p[3], 0.0, 0.0, 0.0)
    elif model in ("RADIAL", "RADIAL_FISHEYE"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        coeffs = (p[3], p[4], 0.0, 0.0)
    elif model == "OPENCV":  # k1 k2 p1 p2, same formula as OpenCV's
        fx, fy, cx, cy = p[:4]
        coeffs = tuple(p[4:8])
    elif model == "FULL_OPENCV":  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's rational model, same order
        fx, fy, cx, cy = p[:4]
        coeffs = tuple(p[4:12])
    else:  # OPENCV_FISHEYE: k1..k4 of theta, as cv2.fisheye
        fx, fy, cx, cy = p[:4]
        coeffs = tuple(p[4:8])
    src = Camera(width, height, fx, fy, cx, cy)  # validates the values
    if not any(coeffs):
        return src, None
    return distorted_pinhole(src, coeffs, undistort, fisheye)


# --------------------------------------------------------------------------- text pre-check


def _check_text_model(mdir: Path) -> None:
    """One-line errors with the line number for malformed cameras.txt / images.txt lines.

    pycolmap would also refuse them, but with a C++ message and no line number; it also
    accepts a zero or non-unit quaternion, which is not a rotation.
    """
    cams = mdir / "cameras.txt"
    if cams.is_file():
        for i, line in enumerate(cams.read_text(errors="replace").splitlines(), start=1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            try:
                int(tok[0]), int(tok[2]), int(tok[3])
                [float(v) for v in tok[4:]]
                if len(tok) < 5:
                    raise ValueError
            except (ValueError, IndexError):
                raise SceneError(f"{cams}:{i}: malformed camera line (expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)") from None
    imgs = mdir / "images.txt"
    if imgs.is_file():
        data_line = 0
        for i, line in enumerate(imgs.read_text(errors="replace").splitlines(), start=1):
            if line.startswith("#"):
                continue
            data_line += 1
            if data_line % 2 == 0:  # the POINTS2D line (may be empty)
                continue
            tok = line.split()
            if not tok:
                data_line -= 1  # tolerate stray blank lines between records
                continue
            try:
                if len(tok) < 10:
                    raise ValueError
                int(tok[0]), int(tok[8])
                q = np.array([float(v) for v in tok[1:5]])
                t = np.array([float(v) for v in tok[5:8]])
            except ValueError:
                raise SceneError(
                    f"{imgs}:{i}: malformed image line (expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)"
                ) from None
            if not np.all(np.isfinite(q)) or not np.all(np.isfinite(t)) or abs(np.linalg.norm(q) - 1.0) > 1e-2:
                raise SceneError(f"{imgs}:{i}: pose of {' '.join(tok[9:])} is not a rotation (quaternion {q.tolist()}, |q| != 1)")


# --------------------------------------------------------------------------- reading


def _depth_for(root: Path, name: str) -> Optional[Path]:
    d = root / "depths"
    if not d.is_dir():
        return None
    for cand in (d / Path(name).with_suffix(".png"), d / (Path(name).stem + ".png")):
        if cand.is_file():
            return cand
    return None


def load_reconstruction(mdir: Path):
    """pycolmap.Reconstruction of a text or binary model; one-line SceneError otherwise."""
    import pycolmap

    if (mdir / "images.txt").is_file() or (mdir / "cameras.txt").is_file():
        _check_text_model(mdir)
    try:
        return pycolmap.Reconstruction(str(mdir))
    except Exception as e:  # pycolmap raises ValueError / IndexError / RuntimeError
        msg = " ".join(str(e).split())
        raise SceneError(f"{mdir}: unreadable COLMAP model ({msg[:200]})") from None


def read(
    path: Path,
    undistort: UndistortMode = "crop",
    test_list: str = "test.txt",
    test_every: Optional[int] = None,
    images_dir: str = "images",
    depth_scale: float = 1000.0,
    depth_points: bool = True,
) -> Scene:
    """Read a canonical scene.

    undistort: "crop" (default) or "keep": the PINHOLE camera non-PINHOLE models map to.
    test_list: query list file (relative to the scene); absent -> every ``test_every``-th
        frame (sorted by name, starting at the first) when given, else no queries.
    depth_points: back-project depths when the model has no points3D.
    """
    check_choice("undistort", undistort, UNDISTORT_MODES)
    root = scene_folder(path)
    mdir = model_dir(root)
    if mdir is None:
        raise SceneError(f"{root}: no COLMAP model (expected sparse/0/ or sparse/ with cameras and images .txt/.bin)")
    img_root = root / images_dir
    if not img_root.is_dir():
        raise SceneError(f"{img_root}: missing images folder")
    rec = load_reconstruction(mdir)
    cams = {cid: camera_to_pinhole(c.model.name, c.width, c.height, c.params, undistort, where=f"{mdir}: camera {cid}")
            for cid, c in rec.cameras.items()}
    frames = _posed_frames(rec, root, mdir, img_root, cams, depth_scale)
    qset = _query_names(root / test_list, test_every, frames)
    names = sorted(frames)
    mapping = [frames[n] for n in names if n not in qset]
    queries = [frames[n] for n in names if n in qset]
    points, colors, source = _initial_points(rec, mapping, depth_points)
    meta = {**_scene_json(root), "points_source": source, "model_dir": str(mdir.relative_to(root))}
    return Scene(
        name=str(meta.get("name") or root.resolve().name),
        root=root,
        mapping=mapping,
        queries=queries,
        points=points,
        colors=colors,
        units=str(meta.get("units", "unknown")),
        format="colmap",
        meta=meta,
    )


def _posed_frames(rec, root: Path, mdir: Path, img_root: Path, cams: dict, depth_scale: float) -> dict[str, Frame]:
    """Frame by image name for every posed image of ``rec`` (unposed ones are logged and
    skipped); ``cams``: camera id -> (native PINHOLE camera, Distortion or None)."""
    frames: dict[str, Frame] = {}
    for im in sorted(rec.images.values(), key=lambda im: im.name):
        if not im.has_pose:
            log.warning("%s: image %s has no pose, skipped", mdir, im.name)
            continue
        pose = im.cam_from_world()
        R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        if not is_rotation(R, 1e-2) or not np.all(np.isfinite(t)):
            raise SceneError(f"{mdir}: pose of image {im.name} is not a rotation")
        img_path = img_root / im.name
        if not img_path.is_file():
            raise SceneError(f"{img_path}: image listed in {mdir.relative_to(root)} but absent")
        native, dist = cams[im.camera_id]
        frames[im.name] = Frame(
            name=im.name, image_path=img_path, camera=native, R=orthonormalize(R), t=t,
            depth_path=_depth_for(root, im.name), depth_scale=depth_scale, native=native, distortion=dist,
        )
    if not frames:
        raise SceneError(f"{mdir}: the model has no posed images")
    return frames


def _query_names(test_list: Path, test_every: Optional[int], frames: dict[str, Frame]) -> set[str]:
    """Query image names: those of ``test_list`` when it exists, else every
    ``test_every``-th name (sorted), else none."""
    if test_list.is_file():
        qset = set()
        for i, name in read_name_list(test_list):
            if name not in frames:
                raise SceneError(f"{test_list}:{i}: {name} is not an image of the model")
            qset.add(name)
        return qset
    return set(split_every(sorted(frames), test_every)[1])


def _initial_points(rec, mapping: list[Frame], depth_points: bool) -> tuple[np.ndarray, np.ndarray, str]:
    """points3D of the model, else the mapping frames' depth back-projected (when
    ``depth_points``), else none: (xyz [P,3], rgb [P,3] uint8, source description)."""
    if len(rec.points3D):
        return (*reconstruction_points(rec), "points3D")
    if depth_points and any(f.depth_path is not None for f in mapping):
        return (*backproject_depth(mapping), "depth back-projection")
    return (*no_points(), "none")


def _scene_json(root: Path) -> dict:
    """The optional ``scene.json`` object ({} when absent); one-line error when malformed."""
    sj = root / "scene.json"
    if not sj.is_file():
        return {}
    try:
        meta = json.loads(sj.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise SceneError(f"{sj}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise SceneError(f"{sj}: expected a JSON object")
    return meta
