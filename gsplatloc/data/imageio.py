"""Image files in one place: header (size, EXIF), strict decoding, orientation.

Every image the project reads, mapping photos and queries alike, goes through
:func:`read_image`:

* decoded in full with Pillow, and refused with a one-line :class:`SceneError` when the
  data is truncated or corrupt (an interrupted upload must never be localized from a
  grey-filled partial decode);
* turned upright by its EXIF orientation tag (how phones store most photos): pixels,
  sizes and intrinsics always refer to the image as it is displayed;
* converted to RGB uint8 [H,W,3]: 16-bit samples scaled by 1/257, grey and palette
  images expanded, alpha composited onto white (NeRF-synthetic convention).

:func:`image_header` reads the size and the EXIF tags from the file header without
decoding the pixels; :func:`list_images` lists the image files of a folder. See ``docs/conventions.md`` (images and intrinsics).
"""
from __future__ import annotations

import io
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import numpy as np

from ..errors import SceneError

__all__ = ["IMAGE_EXTENSIONS", "ImageHeader", "MAX_IMAGE_PIXELS", "decode_image", "image_header", "image_size",
           "list_images", "read_image"]

#: suffixes (lower case) of the files a folder of photos may hold
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")

#: larger images are refused (decompression bombs); 100 MP covers every camera we know
MAX_IMAGE_PIXELS = 100_000_000
#: EXIF tag numbers used here
EXIF_ORIENTATION, EXIF_IFD = 0x0112, 0x8769
#: orientations 5..8 swap width and height (the stored image is transposed)
_TRANSPOSED = (5, 6, 7, 8)


@dataclass(frozen=True)
class ImageHeader:
    """What the file header says. ``width`` x ``height`` is the UPRIGHT size (EXIF
    orientation applied); ``stored_size`` is the size of the pixel array in the file."""

    width: int
    height: int
    orientation: int = 1
    stored_size: tuple[int, int] = (0, 0)
    tags: dict = field(default_factory=dict)  # IFD0 + Exif IFD tags, by number

    @property
    def make_model(self) -> tuple[str, str]:
        return (str(self.tags.get(271, "")).strip(), str(self.tags.get(272, "")).strip())


def _open(path: Path):
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: image not found")
    try:
        return Image.open(path)
    except Exception as e:  # UnidentifiedImageError, OSError, DecompressionBombError...
        raise SceneError(f"{path}: unreadable image ({_why(e)})") from None


def _why(e: Exception) -> str:
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    return text.replace(" (" + str(getattr(e, "filename", "")) + ")", "")[:160]


def _exif_tags(im) -> dict:
    try:
        exif = im.getexif()
    except Exception:
        return {}
    tags = dict(exif)
    try:
        tags.update(dict(exif.get_ifd(EXIF_IFD)))
    except Exception:
        pass
    return tags


def image_header(path: Union[str, Path]) -> ImageHeader:
    """Size (upright) and EXIF tags from the file header, without decoding the pixels."""
    with _open(path) as im:
        w, h = int(im.width), int(im.height)
        tags = _exif_tags(im)
    orientation = int(tags.get(EXIF_ORIENTATION, 1) or 1)
    if orientation not in range(1, 9):
        orientation = 1
    uw, uh = (h, w) if orientation in _TRANSPOSED else (w, h)
    return ImageHeader(uw, uh, orientation, (w, h), tags)


def image_size(path: Union[str, Path]) -> tuple[int, int]:
    """(width, height) of the upright image, from the file header."""
    hdr = image_header(path)
    return hdr.width, hdr.height


def list_images(folder: Union[str, Path]) -> list[str]:
    """Names of the image files directly in ``folder`` (hidden files ignored), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"{folder}: no such folder of images")
    return sorted(p.name for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS)


def read_image(path: Union[str, Path]) -> np.ndarray:
    """RGB uint8 [H,W,3] of the upright image; one-line :class:`SceneError` when the file
    is missing, not an image, truncated or corrupt, or of an unsupported sample type."""
    path = Path(path)
    im = _open(path)
    with im:
        return _decode(im, str(path))


def decode_image(data: bytes, name: str = "image") -> np.ndarray:
    """:func:`read_image` for bytes in memory (an upload); ``name`` goes into errors."""
    from PIL import Image

    if not data:
        raise SceneError(f"{name}: empty file")
    try:
        im = Image.open(io.BytesIO(data))
    except Exception as e:
        raise SceneError(f"{name}: unreadable image ({_why(e)})") from None
    with im:
        return _decode(im, name)


def _decode(im, where: str) -> np.ndarray:
    from PIL import Image, ImageOps

    if im.width * im.height > MAX_IMAGE_PIXELS:
        raise SceneError(f"{where}: image of {im.width}x{im.height} pixels is too large "
                         f"(more than {MAX_IMAGE_PIXELS // 1_000_000} MP)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im.load()  # full decode: truncated or corrupt data raises here
            im = ImageOps.exif_transpose(im)
    except SceneError:
        raise
    except Exception as e:
        raise SceneError(f"{where}: corrupt or truncated image data ({_why(e)})") from None
    return _to_rgb8(im, where)


def _to_rgb8(im, where: str) -> np.ndarray:
    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        a = np.asarray(im)
        if a.dtype != np.uint16 and (a.min(initial=0) < 0 or a.max(initial=0) > 65535):
            raise SceneError(f"{where}: unsupported image sample range for mode {mode}")
        g = (a.astype(np.float32) / 257.0).round().astype(np.uint8)
        return np.repeat(g[:, :, None], 3, axis=2)
    if mode == "F":
        raise SceneError(f"{where}: unsupported image sample type (32-bit float)")
    if mode in ("P", "PA"):
        im = im.convert("RGBA")
    elif mode == "LA":
        im = im.convert("RGBA")
    elif mode not in ("RGB", "RGBA", "L"):
        im = im.convert("RGB")  # CMYK, YCbCr, 1-bit, ...
    a = np.asarray(im)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    elif a.shape[2] == 4:  # alpha composited onto white
        al = a[:, :, 3:4].astype(np.float32) / 255.0
        a = (a[:, :, :3].astype(np.float32) * al + 255.0 * (1.0 - al)).round().astype(np.uint8)
    if a.size == 0:
        raise SceneError(f"{where}: empty image")
    a = np.ascontiguousarray(a, dtype=np.uint8)
    return a if a.flags.writeable else a.copy()
