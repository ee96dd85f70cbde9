"""Format detection and dispatch for :func:`load_scene`."""
from __future__ import annotations

import importlib
from pathlib import Path
from typing import Optional

from ...errors import SceneError
from ..scene import Scene

# format name -> module in this package exposing ``detect(path) -> bool`` and
# ``read(path, **options) -> Scene``. Detection runs in this order.
FORMATS: dict[str, str] = {
    "colmap": "colmap",
    "7scenes": "sevenscenes",
    "cambridge": "cambridge",
    "tum": "tum",
    "nerf": "nerf",
    "images": "photos",  # a plain folder of photos: SfM (keep last: it claims any image-only folder)
}


def _module(fmt: str):
    return importlib.import_module(f"{__package__}.{FORMATS[fmt]}")


def detect_format(path: Path) -> str:
    """Name of the layout found at ``path`` (a key of FORMATS); one-line error if none."""
    path = Path(path)
    if not path.exists():
        raise SceneError(f"{path}: no such scene folder")
    if not path.is_dir():
        raise SceneError(f"{path}: not a folder (a scene is a folder; see docs/formats.md)")
    for fmt in FORMATS:
        if _module(fmt).detect(path):
            return fmt
    raise SceneError(
        f"{path}: unknown scene format (expected one of: {', '.join(FORMATS)}; "
        "a canonical scene has sparse/0 with cameras, images, points3D)"
    )


def load_scene(path: Path, format: Optional[str] = None, max_side: Optional[int] = None, **options) -> Scene:
    """Read the scene at ``path`` into a :class:`Scene`; resize to ``max_side`` if given."""
    path = Path(path)
    if format is None:
        format = detect_format(path)
    elif format not in FORMATS:
        raise SceneError(f"unknown --format {format!r} (choose from {', '.join(FORMATS)})")
    elif not path.is_dir():
        raise SceneError(f"{path}: no such scene folder")
    scene = _module(format).read(path, **options)
    return scene.with_max_side(max_side) if max_side else scene
