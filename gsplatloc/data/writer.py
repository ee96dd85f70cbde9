"""Write a canonical scene (docs/formats.md): images/, sparse/0 (COLMAP text),
test.txt, optional depths/ (16-bit PNG millimetres) and scene.json.

The folder is assembled under a temporary sibling and renamed into place, so an
interrupted write never leaves a half scene behind.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Mapping, Optional, Sequence

import cv2
import numpy as np

from ..errors import SceneError
from ..geometry import rotmat_to_quat
from .scene import Camera, Frame, Scene


def check_output_folder(out: Path, overwrite: bool, hint: str = "choose another --out or remove it") -> None:
    """One-line :class:`SceneError` when ``out`` exists and is not an empty folder, unless
    ``overwrite`` (an empty folder, e.g. made by a writability check, is written into)."""
    out = Path(out)
    if overwrite or not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    raise SceneError(f"{out}: already exists ({hint})")


def write_canonical_scene(
    out: Path,
    mapping: Sequence[Frame],
    queries: Sequence[Frame],
    points: np.ndarray,
    colors: np.ndarray,
    images: Optional[Mapping[str, np.ndarray]] = None,
    depths: Optional[Mapping[str, np.ndarray]] = None,
    meta: Optional[dict] = None,
    overwrite: bool = False,
) -> Path:
    """Write frames, points [P,3] and colours [P,3] uint8 as a canonical scene at ``out``.

    ``images`` maps a frame name to an RGB uint8 [H,W,3] array (else the frame's image
    is loaded and re-encoded, lossless PNG for .png names). ``depths`` maps a name to
    float depth [H,W] in scene units (0 = invalid), written as 16-bit
    units/1000 (millimetres for metric scenes). An existing ``out`` is replaced when it is
    an empty folder or ``overwrite`` is set (:func:`check_output_folder`).
    Returns ``out``.
    """
    out = Path(out)
    check_output_folder(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write(tmp, list(mapping), list(queries), points, colors, images or {}, depths or {}, meta or {})
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def write_scene(scene: Scene, out: Path, overwrite: bool = False) -> Path:
    """Re-write any loaded :class:`Scene` in the canonical format (images re-encoded)."""
    meta = {"name": scene.name, "units": scene.units, "source_format": scene.format, **scene.meta}
    depths = {}
    for f in scene.mapping + scene.queries:
        d = f.load_depth()
        if d is not None:
            depths[f.name] = d
    return write_canonical_scene(out, scene.mapping, scene.queries, scene.points, scene.colors,
                                 depths=depths, meta=meta, overwrite=overwrite)


def _write(root: Path, mapping, queries, points, colors, images, depths, meta) -> None:
    (root / "images").mkdir()
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    frames = mapping + queries
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        raise SceneError(f"{root}: duplicate image names")

    cams: dict[Camera, int] = {}
    for f in frames:
        cams.setdefault(f.camera, len(cams) + 1)
    with open(sparse / "cameras.txt", "w") as fh:
        fh.write("# Camera list with one line of data per camera:\n")
        fh.write("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for cam, cid in cams.items():
            fh.write(f"{cid} PINHOLE {int(cam.width)} {int(cam.height)} "
                     + " ".join(repr(float(v)) for v in (cam.fx, cam.fy, cam.cx, cam.cy)) + "\n")
    with open(sparse / "images.txt", "w") as fh:
        fh.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for i, f in enumerate(frames, start=1):
            q = rotmat_to_quat(f.R)
            vals = " ".join(repr(float(v)) for v in (*q, *f.t))
            fh.write(f"{i} {vals} {cams[f.camera]} {f.name}\n\n")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    with open(sparse / "points3D.txt", "w") as fh:
        fh.write("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        for i, (p, c) in enumerate(zip(pts, cols), start=1):
            fh.write(f"{i} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {int(c[0])} {int(c[1])} {int(c[2])} 0\n")
    (root / "test.txt").write_text("".join(f"{f.name}\n" for f in queries))

    for f in frames:
        dst = root / "images" / f.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        img = images.get(f.name)
        if img is None and f.distortion is None and f.camera == f.native and f.image_path.is_file() \
                and f.image_path.suffix.lower() == dst.suffix.lower():
            shutil.copyfile(f.image_path, dst)
            continue
        if img is None:
            img = f.load_image()
        if not cv2.imwrite(str(dst), cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)):
            raise SceneError(f"{dst}: could not write image")
    if depths:
        (root / "depths").mkdir()
        for name, d in depths.items():
            mm = np.clip(np.round(np.nan_to_num(np.asarray(d, np.float64)) * 1000.0), 0, 65535).astype(np.uint16)
            rel = Path(name)
            # depths/<stem>.png; names in sub-folders keep their folders (stems may repeat there)
            dst = root / "depths" / (rel.with_suffix(".png") if rel.parent != Path(".") else rel.stem + ".png")
            dst.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(dst), mm):
                raise SceneError(f"{dst}: could not write depth")
    meta = dict(meta)
    meta.setdefault("num_mapping", len(mapping))
    meta.setdefault("num_query", len(queries))
    meta.setdefault("pixel_convention", "colmap")
    (root / "scene.json").write_text(json.dumps(meta, indent=2))
