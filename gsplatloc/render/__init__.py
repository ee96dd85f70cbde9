"""Differentiable 3D Gaussian rasterizer (PyTorch on any device; compiled CPU backend).

    from gsplatloc.render import rasterize
    out = rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height,
                    features=None, background=None)

See :func:`rasterize` for shapes and conventions. This package never imports gsplat.
"""
from __future__ import annotations

from .output import RenderOutput
from .rasterize import rasterize
from .sh import eval_sh

__all__ = ["RenderOutput", "eval_sh", "rasterize"]
