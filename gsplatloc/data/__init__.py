"""Scene data: the one :class:`Scene` every reader produces, and its files.

``load_scene(path, format=None, max_side=None)`` auto-detects the layout (canonical
COLMAP scene, 7-Scenes, Cambridge Landmarks, TUM RGB-D, NeRF transforms.json, or a plain
folder of photos, which goes through structure from motion first) unless ``format``
names one; the readers live in :mod:`gsplatloc.data.readers`. Formats: ``docs/formats.md``.
"""
from __future__ import annotations

from .scene import Camera, Distortion, Frame, Scene, read_image  # noqa: F401
from .writer import write_canonical_scene, write_scene  # noqa: F401
from .readers import FORMATS, detect_format, load_scene  # noqa: F401
