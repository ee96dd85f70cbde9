"""EWA projection of 3D Gaussians into one pinhole camera (plain, differentiable torch).

Everything here is ordinary autograd: gradients reach the Gaussian parameters and the
world-to-camera matrix. Culled Gaussians get finite placeholder values (never NaN), so
that their zero gradients stay zero through the backward pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Projection", "project_gaussians", "quat_scale_to_covar"]


@dataclass
class Projection:
    """Per-Gaussian screen-space quantities for one camera.

    Attributes:
        means2d: [N,2] projected centres in pixels (image point convention: the centre
            of pixel (u, v) is (u + 0.5, v + 0.5)).
        conics: [N,3] inverse 2D covariance (a, b, c): q = a dx^2 + 2 b dx dy + c dy^2.
        depths: [N] camera-space z of the centres.
        radii: [N] int32 screen radius in pixels (3 sigma of the major axis), 0 if culled.
        visible: [N] bool, radii > 0.
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    visible: Tensor


def quat_scale_to_covar(quats: Tensor, scales: Tensor) -> Tensor:
    """3D covariances R S S^T R^T.

    Args:
        quats: [N,4] (w, x, y, z), normalised here.
        scales: [N,3] linear standard deviations along the local axes.

    Returns:
        [N,3,3] covariance matrices.
    """
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rot = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)
    m = rot * scales[:, None, :]
    return m @ m.transpose(-1, -2)


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> Projection:
    """Project Gaussians with the EWA splatting approximation (3DGS / gsplat semantics).

    The perspective Jacobian is evaluated at the centre, with x/z and y/z clamped to
    1.3x the half field of view (as 3DGS does) so that Gaussians far outside the frustum
    do not blow up. ``eps2d`` is added to the diagonal of the 2D covariance. A Gaussian
    is culled when its depth is outside (near_plane, far_plane), when its 2D covariance
    is degenerate, or when its 3-sigma disc misses the image.

    Args:
        means: [N,3] world positions.
        quats: [N,4] rotations (w, x, y, z), need not be unit.
        scales: [N,3] linear scales.
        viewmat: [4,4] world-to-camera matrix.
        K: [3,3] pinhole intrinsics.
        width, height: image size in pixels.

    Returns:
        A :class:`Projection`.
    """
    R = viewmat[:3, :3]
    t = viewmat[:3, 3]
    p_cam = means @ R.transpose(0, 1) + t  # [N,3]
    x, y, z = p_cam.unbind(-1)
    in_depth = (z > near_plane) & (z < far_plane)
    z_safe = torch.where(in_depth, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xz = x / z_safe
    yz = y / z_safe
    J = _ewa_jacobian(xz, yz, z_safe, K, width, height)

    cov3d = quat_scale_to_covar(quats, scales)
    cov_cam = R @ cov3d @ R.transpose(0, 1)  # [N,3,3]
    cov2d = J @ cov_cam @ J.transpose(-1, -2)  # [N,2,2]
    a = cov2d[:, 0, 0] + eps2d
    b = 0.5 * (cov2d[:, 0, 1] + cov2d[:, 1, 0])
    c = cov2d[:, 1, 1] + eps2d
    det = a * c - b * b
    ok = in_depth & (det > 0)
    det_safe = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)

    means2d = torch.stack([fx * xz + cx, fy * yz + cy], dim=-1)
    means2d = torch.where(in_depth[:, None], means2d, torch.zeros_like(means2d))
    radii, visible = _screen_radii(a, c, det, ok, means2d, width, height)
    return Projection(means2d=means2d, conics=conics, depths=z, radii=radii, visible=visible)


def _ewa_jacobian(xz: Tensor, yz: Tensor, z: Tensor, K: Tensor, width: int, height: int) -> Tensor:
    """[N,2,3] perspective Jacobian at the centres (x/z = ``xz``, y/z = ``yz``, depth ``z``
    [N]), with the tangents clamped to 1.3x the half field of view as 3DGS does."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = z * torch.minimum(torch.maximum(xz, -lim_x_neg), lim_x_pos)
    ty = z * torch.minimum(torch.maximum(yz, -lim_y_neg), lim_y_pos)
    rz = 1.0 / z
    zeros = torch.zeros_like(z)
    return torch.stack(
        [fx * rz, zeros, -fx * tx * rz * rz, zeros, fy * rz, -fy * ty * rz * rz], dim=-1
    ).reshape(-1, 2, 3)


@torch.no_grad()
def _screen_radii(a: Tensor, c: Tensor, det: Tensor, ok: Tensor, means2d: Tensor, width: int,
                  height: int) -> tuple[Tensor, Tensor]:
    """(radii [N] int32, visible [N] bool): 3 sigma of the 2D covariance's major axis
    (a, c, det [N]), 0 where culled (``ok`` false, or the disc misses the image)."""
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))  # as 3DGS
    radius = torch.ceil(3.0 * torch.sqrt(lam.clamp_min(0)))
    mx, my = means2d[:, 0], means2d[:, 1]
    on_image = (
        (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
    )
    visible = ok & (radius > 0) & on_image & torch.isfinite(radius)
    radii = torch.where(visible, radius, torch.zeros_like(radius)).to(torch.int32)
    return radii, visible
