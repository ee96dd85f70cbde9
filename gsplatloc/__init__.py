"""gsplatloc: visual localization with 3D Gaussian Splatting (after GSplatLoc).

Stages, one sub-package each: ``scenes`` (readers, generated room), ``features``
(XFeat), ``render`` (differentiable Gaussian rasterizer), ``mapping`` (Feature-3DGS
training, map files), ``localize`` (Coarse / Fine / Base) and ``evaluation``.
Importing the top-level package is cheap: sub-packages load on first use.
"""
from __future__ import annotations

__version__ = "1.0.0"

from .errors import GsplatlocError, MapError, SceneError  # noqa: F401
