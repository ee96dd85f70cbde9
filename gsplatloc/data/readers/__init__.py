"""Scene readers, one module per layout, behind :func:`load_scene` (see ``registry``)."""
from __future__ import annotations

from .registry import FORMATS, detect_format, load_scene  # noqa: F401
