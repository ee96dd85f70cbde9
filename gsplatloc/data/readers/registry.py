"""Format detection and dispatch for :func:`load_scene`."""
from __future__ import annotations

import importlib
import inspect
import logging
from pathlib import Path
from typing import Optional

from ...errors import SceneError
from ..scene import Scene

log = logging.getLogger(__name__)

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

# Options callers may pass to every reader whatever the format (``build-map --query-every K``
# passes both spellings): a reader that does not declare one ignores it. Any other option a
# reader does not declare is an error.
COMMON_OPTIONS = ("test_every", "query_every")


def _module(fmt: str):
    return importlib.import_module(f"{__package__}.{FORMATS[fmt]}")


def reader_options(fmt: str) -> tuple[str, ...]:
    """The keyword options the ``fmt`` reader's ``read(path, ...)`` declares."""
    params = list(inspect.signature(_module(fmt).read).parameters.values())[1:]
    return tuple(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def check_options(fmt: str, options: dict) -> dict:
    """``options`` the ``fmt`` reader accepts: common options it does not declare are
    dropped; any other undeclared option is a one-line SceneError naming it and the
    accepted ones."""
    accepted = reader_options(fmt)
    unknown = [k for k in options if k not in accepted and k not in COMMON_OPTIONS]
    if unknown:
        raise SceneError(f"unknown option {', '.join(map(repr, unknown))} for the {fmt} reader "
                         f"(accepted: {', '.join(accepted)})")
    dropped = sorted(k for k in options if k not in accepted)
    if dropped:
        log.debug("%s reader: options %s do not apply", fmt, dropped)
    return {k: v for k, v in options.items() if k in accepted}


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
    """Read the scene at ``path`` into a :class:`Scene`; resize to ``max_side`` if given.

    options: keyword options of the format's reader (see its ``read``); an option the
    reader does not take is a one-line SceneError, except the :data:`COMMON_OPTIONS`
    (``test_every``, ``query_every``), which readers without a query split ignore.
    """
    path = Path(path)
    if format is None:
        format = detect_format(path)
    elif format not in FORMATS:
        raise SceneError(f"unknown --format {format!r} (choose from {', '.join(FORMATS)})")
    elif not path.is_dir():
        raise SceneError(f"{path}: no such scene folder")
    scene = _module(format).read(path, **check_options(format, options))
    return scene.with_max_side(max_side) if max_side else scene
