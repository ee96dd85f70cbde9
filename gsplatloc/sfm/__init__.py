"""Structure from motion with pycolmap: photos or a video -> a canonical scene.

``run_sfm(images, out)`` (``gsplatloc sfm``); video frames: :mod:`.video`.
"""
from __future__ import annotations

from .pipeline import SfmReport, run_sfm  # noqa: F401
