"""Intrinsics for loose query images: ``--intrinsics``, a COLMAP cameras file, or EXIF.

:func:`parse_intrinsics` is the one parser of ``"fx,fy,cx,cy"`` text, for the CLI's
``--intrinsics`` and the service's ``intrinsics`` form field alike, with one rule
(:func:`check_intrinsics`): finite values, fx, fy > 0, cx, cy > 0 and, where the image
size is known, the principal point inside the image (what the localizer requires).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import SceneError
from ..geometry import intrinsics_matrix, resize_intrinsics
from .imageio import image_header, image_size

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
INTRINSICS_EXAMPLE = "fx,fy,cx,cy in pixels"


def parse_numbers(text: Optional[str], n: int, field: str, example: str) -> np.ndarray:
    """``n`` finite numbers [n] float64 from text separated by commas and/or spaces;
    one-line :class:`SceneError` naming ``field`` otherwise."""
    if text is None or not str(text).strip():
        raise SceneError(f"missing {field} ({example})")
    parts = [p for p in re.split(r"[,\s]+", str(text).strip()) if p]
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise SceneError(f"{field} must be {n} comma-separated numbers ({example}), got {_short(text)!r}") from None
    if len(vals) != n:
        raise SceneError(f"{field} must be {n} comma-separated numbers ({example}), got {len(vals)}")
    if not np.all(np.isfinite(vals)):
        raise SceneError(f"{field} must be finite numbers, got {_short(text)!r}")
    return vals


def check_intrinsics(K: np.ndarray, size: Optional[tuple[int, int]] = None, field: str = "intrinsics") -> None:
    """One-line :class:`SceneError` unless K [3,3] has fx, fy > 0 and cx, cy > 0 and, when
    ``size`` (width, height) is given, the principal point inside the image."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if fx <= 0 or fy <= 0:
        raise SceneError(f"{field}: focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    if cx <= 0 or cy <= 0:
        raise SceneError(f"{field}: the principal point must be positive, got cx={cx:g}, cy={cy:g}")
    if size is not None and not (cx < size[0] and cy < size[1]):
        raise SceneError(f"{field}: principal point ({cx:g}, {cy:g}) lies outside the {size[0]}x{size[1]} image "
                         "(intrinsics for another image size?)")


def parse_intrinsics(text: Optional[str], size: Optional[tuple[int, int]] = None,
                     field: str = "--intrinsics") -> np.ndarray:
    """``"fx,fy,cx,cy"`` (pixels of the upright image, COLMAP convention) -> K [3,3] float64,
    checked by :func:`check_intrinsics` (against ``size`` (width, height) when given)."""
    fx, fy, cx, cy = parse_numbers(text, 4, field, INTRINSICS_EXAMPLE)
    K = intrinsics_matrix(fx, fy, cx, cy)
    check_intrinsics(K, size, field)
    return K


def _short(text, n: int = 60) -> str:
    """``text`` on one line, cut to ``n`` characters (for error messages)."""
    s = " ".join(str(text).split())
    return s if len(s) <= n else s[: n - 3] + "..."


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
        return parse_intrinsics(intrinsics, image_size(path))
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
