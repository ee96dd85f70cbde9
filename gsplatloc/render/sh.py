"""Real spherical harmonics up to degree 3 (the 3DGS / gsplat basis and constants)."""
from __future__ import annotations

from torch import Tensor

__all__ = ["eval_sh", "num_sh_bases"]

from ..util.constants import SH_C0 as _C0  # noqa: E402
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
       -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
       0.3731763325901154, -0.4570457994644658, 1.445305721320277,
       -0.5900435899266435)


def num_sh_bases(degree: int) -> int:
    """Number of SH coefficients per channel for ``degree``: (degree + 1)^2."""
    return (degree + 1) ** 2


def eval_sh(degree: int, coeffs: Tensor, dirs: Tensor) -> Tensor:
    """Evaluate real spherical harmonics (3DGS convention, no +0.5 offset here).

    Args:
        degree: SH degree d in 0..3.
        coeffs: [..., K, C] coefficients, K >= (d+1)^2 (extra ones are ignored).
        dirs: [..., 3] viewing directions (normalised here; zero vectors give the
            degree-0 term only).

    Returns:
        [..., C] = sum_k coeffs[..., k, :] * Y_k(dir).
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be in 0..3, got {degree}")
    k_needed = num_sh_bases(degree)
    if coeffs.shape[-2] < k_needed:
        raise ValueError(
            f"sh degree {degree} needs {k_needed} coefficients, got {coeffs.shape[-2]}"
        )
    result = _C0 * coeffs[..., 0, :]
    if degree == 0:
        return result
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    result = result - _C1 * y * coeffs[..., 1, :] + _C1 * z * coeffs[..., 2, :] \
        - _C1 * x * coeffs[..., 3, :]
    if degree == 1:
        return result
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    result = (
        result
        + _C2[0] * xy * coeffs[..., 4, :]
        + _C2[1] * yz * coeffs[..., 5, :]
        + _C2[2] * (2.0 * zz - xx - yy) * coeffs[..., 6, :]
        + _C2[3] * xz * coeffs[..., 7, :]
        + _C2[4] * (xx - yy) * coeffs[..., 8, :]
    )
    if degree == 2:
        return result
    result = (
        result
        + _C3[0] * y * (3.0 * xx - yy) * coeffs[..., 9, :]
        + _C3[1] * xy * z * coeffs[..., 10, :]
        + _C3[2] * y * (4.0 * zz - xx - yy) * coeffs[..., 11, :]
        + _C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * coeffs[..., 12, :]
        + _C3[4] * x * (4.0 * zz - xx - yy) * coeffs[..., 13, :]
        + _C3[5] * z * (xx - yy) * coeffs[..., 14, :]
        + _C3[6] * x * (xx - 3.0 * yy) * coeffs[..., 15, :]
    )
    return result
