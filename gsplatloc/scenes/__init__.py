"""Compatibility alias: scene data moved to :mod:`gsplatloc.data` (readers in
:mod:`gsplatloc.data.readers`, the generated room in :mod:`gsplatloc.synthetic`,
structure from motion in :mod:`gsplatloc.sfm`). ``from gsplatloc.scenes import
load_scene`` keeps working."""
from __future__ import annotations

from ..data import (  # noqa: F401
    FORMATS, Camera, Distortion, Frame, Scene, detect_format, load_scene, read_image,
    write_canonical_scene, write_scene)
