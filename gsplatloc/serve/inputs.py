"""Checking the form fields and the uploaded image of ``POST /v1/localize``.

Every problem is a :class:`BadRequest` with an HTTP status and a one-line message; the
service answers it as ``{"error": message}`` and keeps serving.
"""
from __future__ import annotations

import io
import re
import warnings
from contextlib import contextmanager
from typing import Iterator, Optional

import numpy as np

from ..data import intrinsics
from ..errors import GsplatlocError, SceneError
from ..geometry import quat_to_rotmat

#: image formats accepted (Pillow's names; MPO is how Pillow names many phone JPEGs)
ACCEPTED_FORMATS = ("JPEG", "MPO", "PNG")
_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


class BadRequest(Exception):
    """An input the service refuses: ``status`` (4xx) and a one-line ``message``."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(" ".join(str(message).split()))
        self.status = status

    @property
    def message(self) -> str:
        return str(self)


@contextmanager
def _as_bad_request() -> Iterator[None]:
    """Turn a :class:`SceneError` of the shared parsers into a 400 with the same line."""
    try:
        yield
    except SceneError as e:
        raise BadRequest(str(e)) from None


def parse_numbers(text: Optional[str], n: int, field: str, example: str) -> np.ndarray:
    """``n`` finite numbers [n] separated by commas (spaces allowed); else a 400."""
    with _as_bad_request():
        return intrinsics.parse_numbers(text, n, field, example)


def parse_intrinsics(text: Optional[str]) -> np.ndarray:
    """The ``intrinsics`` field ``"fx,fy,cx,cy"`` -> K [3,3], by the rule of
    :func:`gsplatloc.data.intrinsics.parse_intrinsics`; else a 400."""
    with _as_bad_request():
        return intrinsics.parse_intrinsics(text, field="intrinsics")


def check_principal_point(K: np.ndarray, width: int, height: int) -> None:
    """400 unless K's principal point lies inside the ``width`` x ``height`` upload."""
    with _as_bad_request():
        intrinsics.check_intrinsics(K, (width, height))


def parse_prior(qvec: Optional[str], tvec: Optional[str]) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Optional prior pose: ``qvec`` "w,x,y,z" and ``tvec`` "x,y,z" (world-to-camera), both or neither."""
    given = [v is not None and str(v).strip() != "" for v in (qvec, tvec)]
    if not any(given):
        return None
    if not all(given):
        raise BadRequest("a prior needs both qvec (w,x,y,z) and tvec (x,y,z)")
    q = parse_numbers(qvec, 4, "qvec", "w,x,y,z")
    if np.linalg.norm(q) < 1e-6:
        raise BadRequest("qvec has zero norm (not a rotation)")
    t = parse_numbers(tvec, 3, "tvec", "x,y,z")
    return quat_to_rotmat(q), t


def parse_variant(value: Optional[str], default: str) -> str:
    from ..localize.localizer import VARIANTS

    v = default if value is None or not str(value).strip() else str(value).strip().lower()
    if v not in VARIANTS:
        raise BadRequest(f"unknown variant {_short(value)!r} (coarse, base or fine)")
    return v


def parse_id(value: Optional[str], field: str) -> Optional[str]:
    """A client-chosen id (session, request id): 1-128 of A-Z a-z 0-9 . _ : -"""
    if value is None or value == "":
        return None
    if not _ID.match(value):
        raise BadRequest(f"{field} must be 1-128 characters of A-Z a-z 0-9 . _ : -, got {_short(value)!r}")
    return value


def decode_upload(data: bytes, name: str, max_pixels: int) -> np.ndarray:
    """RGB uint8 [H,W,3] of an uploaded JPEG/PNG (upright by its EXIF orientation).

    The size is checked from the header before any pixel is decoded (413 over
    ``max_pixels``); other formats are 415; not an image, truncated or corrupt data 400.
    """
    from PIL import Image

    from ..data.imageio import decode_image

    if not data:
        raise BadRequest(f"{name}: empty file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:  # reads the header only
                fmt, (w, h) = im.format, im.size
    except Image.DecompressionBombError as e:
        raise BadRequest(f"{name}: image too large ({_short(str(e), 120)})", 413) from None
    except Image.UnidentifiedImageError:
        raise BadRequest(f"{name}: not an image (JPEG or PNG expected)") from None
    except Exception as e:
        raise BadRequest(f"{name}: not an image (JPEG or PNG expected; {_short(str(e) or type(e).__name__, 120)})") \
            from None
    if fmt not in ACCEPTED_FORMATS:
        raise BadRequest(f"{name}: {fmt} images are not accepted (JPEG or PNG)", 415)
    if w * h > max_pixels:
        raise BadRequest(f"{name}: image of {w}x{h} pixels is too large (more than {max_pixels / 1e6:g} MP)", 413)
    try:
        return decode_image(data, name)
    except GsplatlocError as e:
        raise BadRequest(str(e), 413 if "too large" in str(e) else 400) from None


def _short(text, n: int = 60) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= n else s[: n - 3] + "..."


def finite_list(a) -> Optional[list]:
    if a is None:
        return None
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]
