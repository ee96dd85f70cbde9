"""Numbers with a meaning that more than one stage relies on."""
from __future__ import annotations

#: the zeroth real spherical-harmonic basis value Y_0^0 = 1 / (2 sqrt(pi)); a 3DGS colour
#: is ``SH_C0 * f_dc + 0.5``
SH_C0 = 0.28209479177387814

#: the image side (longer side, pixels) at which pixel thresholds are stated: XFeat's
#: default query and feature-target resolution; thresholds scale with side / 640
REFERENCE_SIDE_PX = 640
