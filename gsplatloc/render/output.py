""":class:`RenderOutput`, the result of :func:`gsplatloc.render.rasterize` (every backend)."""
from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

__all__ = ["RenderOutput"]


@dataclass
class RenderOutput:
    """Result of :func:`rasterize` for one camera.

    Attributes:
        rgb: [H,W,3] colour, composited over the background.
        features: [H,W,D] feature map, or [P,D] at ``feature_pixels``, or None when no
            features were given. Composited over a zero background.
        depth: [H,W] expected depth sum(w_i z_i) / sum(w_i); 0 where alpha is 0.
        alpha: [H,W] accumulated opacity 1 - T.
        radii: [N] int32 screen radius in pixels, 0 for culled Gaussians.
        visible: [N] bool, radii > 0.
        means2d: [N,2] projected centres in pixels, a non-leaf tensor of the graph:
            call ``out.means2d.retain_grad()`` before ``backward()`` to read the
            screen-space gradient (3DGS densification).
        depths: [N] camera-space depth of every Gaussian centre.
    """

    rgb: Tensor
    features: Tensor | None
    depth: Tensor
    alpha: Tensor
    radii: Tensor
    visible: Tensor
    means2d: Tensor
    depths: Tensor
