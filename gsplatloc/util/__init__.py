"""Small helpers shared by every stage: atomic file writes, file stamps, JSON, device resolution."""
from __future__ import annotations

from .device import resolve_device  # noqa: F401
from .files import atomic_path, atomic_write_text, check_writable, file_stamp  # noqa: F401
from .jsonio import dumps_json, to_jsonable, write_json  # noqa: F401
