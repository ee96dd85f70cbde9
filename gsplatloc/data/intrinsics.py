"""Intrinsics for loose query images: ``--intrinsics``, a COLMAP cameras file, or EXIF."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import SceneError
from ..geometry import intrinsics_matrix, resize_intrinsics
from .imageio import image_header, image_size

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


def parse_intrinsics(text: str) -> np.ndarray:
    """``fx,fy,cx,cy`` -> K [3,3]."""
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise SceneError(f"--intrinsics: expected fx,fy,cx,cy, got {text!r}") from None
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise SceneError(f"--intrinsics: focal lengths must be positive and values finite, got {text!r}")
    return intrinsics_matrix(fx, fy, cx, cy)


def read_colmap_cameras(path: Path) -> list[tuple[int, int, np.ndarray]]:
    """COLMAP cameras.txt -> [(width, height, K)] for its pinhole cameras."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: cameras file not found")
    cams = []
    for ln, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            model, w, h = parts[1], int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except (IndexError, ValueError):
            raise SceneError(f"{path}:{ln}: malformed camera line") from None
        if model == "PINHOLE" and len(params) == 4:
            K = intrinsics_matrix(*params)
        elif model == "SIMPLE_PINHOLE" and len(params) == 3:
            K = intrinsics_matrix(params[0], params[0], params[1], params[2])
        else:
            raise SceneError(f"{path}:{ln}: camera model {model} has distortion; undistort the images first "
                             "(or build a scene and let the reader undistort)")
        cams.append((w, h, K))
    if not cams:
        raise SceneError(f"{path}: no cameras")
    return cams


def exif_intrinsics(path: Path) -> np.ndarray:
    """Approximate K from EXIF: 35 mm-equivalent focal length (or focal length and sensor
    resolution), principal point at the image centre. Approximate by nature."""
    hdr = image_header(path)
    w, h, tags = hdr.width, hdr.height, hdr.tags
    f35 = tags.get(0xA405)  # FocalLengthIn35mmFilm
    f_px = None
    if f35:
        f_px = float(f35) / 36.0 * max(w, h)
    else:
        f_mm, xres, unit = tags.get(0x920A), tags.get(0xA20E), tags.get(0xA210)  # FocalLength, FocalPlaneXRes, unit
        if f_mm and xres and unit in (2, 3):
            per_mm = float(xres) / (25.4 if unit == 2 else 10.0)
            f_px = float(f_mm) * per_mm
    if not f_px or not np.isfinite(f_px) or f_px <= 0:
        raise SceneError(f"{path}: no usable focal length in EXIF (give --intrinsics fx,fy,cx,cy)")
    return intrinsics_matrix(f_px, f_px, w / 2.0, h / 2.0)


def intrinsics_for_image(path: Path, intrinsics: Optional[str] = None, camera: Optional[Path] = None,
                         exif: bool = False) -> np.ndarray:
    """K [3,3] for a loose image from the first source given; clear error if none."""
    if intrinsics:
        return parse_intrinsics(intrinsics)
    if camera is not None:
        w, h = image_size(path)
        cams = read_colmap_cameras(camera)
        same = [K for cw, ch, K in cams if (cw, ch) == (w, h)]
        if same:
            return same[0]
        if len(cams) == 1:  # one camera at another resolution: scale it
            cw, ch, K = cams[0]
            return resize_intrinsics(K, cw, ch, w, h)
        raise SceneError(f"{camera}: no camera of size {w}x{h} for {path}")
    if exif:
        return exif_intrinsics(path)
    raise SceneError(f"{path}: intrinsics unknown (give --intrinsics fx,fy,cx,cy, --camera cameras.txt or --exif)")
