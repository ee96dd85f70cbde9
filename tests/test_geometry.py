"""geometry.py: rotations against SciPy and literal known poses, the camera conventions
(world-to-camera, OpenCV axes, COLMAP pixel centres), projection, look_at, OpenGL poses."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.autograd.functional import jacobian

from gsplatloc.errors import GsplatlocError, SceneError
from gsplatloc.geometry import (
    c2w_to_w2c, camera_center, check_rotation, intrinsics_matrix, is_rotation, look_at, opengl_c2w_to_w2c,
    orthonormalize, project, quat_to_rotmat, quat_to_rotmat_torch, resize_intrinsics, rot90_camera,
    rotation_angle_deg, rotation_from_axis_angle, rotmat_to_quat, skew_torch, so3_exp_torch, viewmat,
)

# --------------------------------------------------------------------------- rotations

# literal poses: (w, x, y, z) and the matrix they mean
Q_Z90 = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # 90 deg about +z: x -> y
R_Z90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
Q_111 = (0.5, 0.5, 0.5, 0.5)  # 120 deg about (1,1,1): x -> y -> z -> x
R_111 = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
Q_X180 = (0.0, 1.0, 0.0, 0.0)
R_X180 = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]


@pytest.mark.parametrize("q,R", [(Q_Z90, R_Z90), (Q_111, R_111), (Q_X180, R_X180), ((1.0, 0, 0, 0), np.eye(3))])
def test_quaternion_literal_poses(q, R):
    np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-15)
    np.testing.assert_allclose(quat_to_rotmat(2.5 * np.array(q)), R, atol=1e-15)  # normalised first
    np.testing.assert_allclose(rotmat_to_quat(R), q, atol=1e-15)
    np.testing.assert_allclose(quat_to_rotmat_torch(torch.tensor(q, dtype=torch.float64) * 3).numpy(), R, atol=1e-15)
    np.testing.assert_allclose(quat_to_rotmat(q) @ [1.0, 0, 0], np.asarray(R)[:, 0], atol=1e-15)  # column vectors


def test_quaternion_round_trips_against_scipy():
    rots = Rotation.random(200, random_state=0)
    # every branch of rotmat_to_quat: positive trace, and 180-degree turns about each axis
    extra = Rotation.from_rotvec(np.pi * np.eye(3) * 0.999)
    for rot in list(rots) + list(extra):
        R = rot.as_matrix()
        x, y, z, w = rot.as_quat()  # SciPy is scalar-last
        q_ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        np.testing.assert_allclose(quat_to_rotmat(q_ref), R, atol=1e-14)
        q = rotmat_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-14
        np.testing.assert_allclose(q, q_ref, atol=1e-12)
        np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-14)
    Rs = torch.as_tensor(rots.as_matrix())
    qs = torch.as_tensor(np.stack([rotmat_to_quat(R) for R in rots.as_matrix()]))
    torch.testing.assert_close(quat_to_rotmat_torch(qs), Rs, atol=1e-14, rtol=0)
    # batched shapes
    assert quat_to_rotmat_torch(qs.reshape(20, 10, 4)).shape == (20, 10, 3, 3)


def test_invalid_quaternion_and_rotation_checks():
    with pytest.raises(GsplatlocError, match="invalid quaternion"):
        quat_to_rotmat([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(GsplatlocError, match="invalid quaternion"):
        quat_to_rotmat([np.nan, 0.0, 0.0, 1.0])
    R = quat_to_rotmat(Q_111)
    assert is_rotation(R) and not is_rotation(-R) and not is_rotation(1.01 * R) and not is_rotation(R[:2])
    assert not is_rotation(np.where(np.eye(3) > 0, np.nan, 0))
    with pytest.raises(SceneError, match="images.txt:3.*not a rotation"):
        check_rotation(-R, "images.txt:3")
    noisy = R + np.random.default_rng(0).normal(0, 0.01, (3, 3))
    Rn = orthonormalize(noisy)
    assert is_rotation(Rn, tol=1e-12) and rotation_angle_deg(Rn, R) < 2.0
    np.testing.assert_allclose(orthonormalize(R), R, atol=1e-15)


def test_axis_angle_and_angle_between():
    rng = np.random.default_rng(1)
    for v in rng.normal(size=(50, 3)):
        np.testing.assert_allclose(rotation_from_axis_angle(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-14)
    np.testing.assert_array_equal(rotation_from_axis_angle([0.0, 0, 0]), np.eye(3))
    np.testing.assert_allclose(rotation_from_axis_angle([0, 0, math.pi / 2]), R_Z90, atol=1e-15)
    R = Rotation.random(random_state=3).as_matrix()
    for deg in (0.5, 10.0, 90.0, 179.0):
        dR = rotation_from_axis_angle(np.radians(deg) * np.array([0.6, 0.0, 0.8]))
        assert rotation_angle_deg(dR @ R, R) == pytest.approx(deg, abs=1e-6)
        assert rotation_angle_deg(R, dR @ R) == pytest.approx(deg, abs=1e-6)


# so3_exp_torch: magnitudes on both sides of its small-angle branch (|w|^2 < 1e-8)
ANGLES = [0.0, 1e-12, 1e-7, 5e-5, 9.99e-5, 1.001e-4, 3e-4, 1e-2, 0.5, 2.0, 3.1]


def test_so3_exp_matches_scipy_both_branches():
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(len(ANGLES), 3))
    w = axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.array(ANGLES)[:, None]
    ref = Rotation.from_rotvec(w).as_matrix()
    got = so3_exp_torch(torch.as_tensor(w)).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-15, rtol=0)
    got32 = so3_exp_torch(torch.as_tensor(w, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(got32, ref, atol=2e-7, rtol=0)
    # batched [2,k,3] -> [2,k,3,3], orthonormal
    b = so3_exp_torch(torch.as_tensor(w).reshape(1, -1, 3).repeat(2, 1, 1))
    assert b.shape == (2, len(ANGLES), 3, 3)
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(b @ b.transpose(-1, -2), eye.expand_as(b), atol=1e-14, rtol=0)
    # either side of the branch boundary, as close as float64 allows
    k = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
    for th in (1e-4 * (1 - 1e-12), 1e-4 * (1 + 1e-12)):
        got = so3_exp_torch(torch.as_tensor(k * th)).numpy()
        np.testing.assert_allclose(got, Rotation.from_rotvec(k * th).as_matrix(), atol=2e-16, rtol=0)


def test_so3_exp_derivative_at_zero_is_the_generators():
    """d/dw (exp(w) v) at w = 0 is -[v]x (finite through the small-angle branch), and the
    exponential of a skew matrix's vector undoes its cross product at first order."""
    v = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    J = jacobian(lambda w: so3_exp_torch(w) @ v, torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(J, -skew_torch(v), atol=1e-15, rtol=0)
    u = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64)
    torch.testing.assert_close(skew_torch(v) @ u, torch.linalg.cross(v, u))


# --------------------------------------------------------------------------- poses and cameras


def test_look_at():
    C = np.array([2.0, -1.0, 1.5])
    target = np.array([0.0, 0.5, 0.3])
    R, t = look_at(C, target, up=(0.0, 0.0, 1.0))
    assert is_rotation(R, tol=1e-12)
    np.testing.assert_allclose(camera_center(R, t), C, atol=1e-14)
    z = (target - C) / np.linalg.norm(target - C)
    np.testing.assert_allclose(R[2], z, atol=1e-14)  # optical axis through the target
    assert R[1] @ np.array([0.0, 0.0, 1.0]) < 0  # image y (down) opposite world up
    K = intrinsics_matrix(100.0, 100.0, 32.0, 24.0)
    uv, depth = project(target[None], R, t, K)
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-12)  # on the principal point
    assert depth[0] == pytest.approx(np.linalg.norm(target - C))
    above = target + np.array([0.0, 0.0, 0.2])
    assert project(above[None], R, t, K)[0][0, 1] < 24.0  # higher in the world = up in the image
    # looking straight down the up axis: still a valid camera
    Rd, td = look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0])
    assert is_rotation(Rd, tol=1e-12)
    np.testing.assert_allclose(Rd[2], [0.0, 0.0, -1.0], atol=1e-14)


def test_c2w_w2c_and_viewmat():
    rot = Rotation.from_rotvec([0.2, -0.4, 0.9]).as_matrix()
    C = np.array([1.0, 2.0, -3.0])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = rot, C
    R, t = c2w_to_w2c(c2w)
    np.testing.assert_allclose(R, rot.T, atol=1e-15)
    np.testing.assert_allclose(camera_center(R, t), C, atol=1e-14)
    M = viewmat(R, t)
    np.testing.assert_allclose(M @ c2w, np.eye(4), atol=1e-14)
    R34, t34 = c2w_to_w2c(c2w[:3])  # 3x4 accepted
    np.testing.assert_array_equal(R34, R)
    np.testing.assert_array_equal(t34, t)
    X = np.array([0.5, -0.2, 4.0])
    np.testing.assert_allclose(M[:3, :3] @ X + M[:3, 3], R @ X + t)


def test_opengl_camera_to_opencv():
    """An OpenGL / NeRF camera looks down its -z with y up: after conversion, a point in
    front of it has positive depth, and a point above its axis is above the principal point."""
    rot = Rotation.from_rotvec([0.1, 0.3, -0.2]).as_matrix()  # columns: camera x, y (up), z (back) in world
    C = np.array([0.5, -1.0, 2.0])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = rot, C
    R, t = opengl_c2w_to_w2c(c2w)
    assert is_rotation(R, tol=1e-12)
    np.testing.assert_allclose(camera_center(R, t), C, atol=1e-14)
    np.testing.assert_allclose(R[0], rot[:, 0], atol=1e-15)  # x kept
    np.testing.assert_allclose(R[1], -rot[:, 1], atol=1e-15)  # y flipped (down)
    np.testing.assert_allclose(R[2], -rot[:, 2], atol=1e-15)  # z flipped (forward)
    K = intrinsics_matrix(200.0, 200.0, 50.0, 40.0)
    ahead = C - 3.0 * rot[:, 2]
    uv, z = project(np.stack([ahead, ahead + 0.5 * rot[:, 1]]), R, t, K)
    assert z[0] == pytest.approx(3.0) and z[1] == pytest.approx(3.0)
    np.testing.assert_allclose(uv[0], [50.0, 40.0], atol=1e-12)
    assert uv[1, 1] < 40.0 and uv[1, 0] == pytest.approx(50.0)
    np.testing.assert_array_equal(c2w[:3, :3], rot)  # the input is not modified


def test_project():
    K = intrinsics_matrix(100.0, 120.0, 32.5, 24.25)
    R = rotation_from_axis_angle([0.0, 0.0, math.pi / 2])  # R_Z90
    t = np.array([0.1, -0.2, 1.0])
    X = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, -5.0]])
    uv, z = project(X, R, t, K)
    Xc = np.array([-2.0 + 0.1, 1.0 - 0.2, 3.0 + 1.0])  # R_Z90 @ (1, 2, 3) + t
    np.testing.assert_allclose(z[0], 4.0)
    np.testing.assert_allclose(uv[0], [100.0 * Xc[0] / 4.0 + 32.5, 120.0 * Xc[1] / 4.0 + 24.25], atol=1e-12)
    assert z[1] < 0  # behind the camera: negative depth, for the caller to mask
    # the optical axis meets the image at the principal point; pixel (u, v) is centred at +0.5
    uv0, _ = project(-np.linalg.solve(R, t)[None] + R[2] * 2.0, R, t, K)
    np.testing.assert_allclose(uv0[0], [32.5, 24.25], atol=1e-12)


def test_resize_intrinsics_is_exact_in_the_pixel_convention():
    """Halving an image by 2x2 averaging keeps a point at the same place when K is scaled by
    the size ratio (pixel centres at +0.5: no half-pixel shift)."""
    K = intrinsics_matrix(100.0, 100.0, 40.0, 30.0)
    K2 = resize_intrinsics(K, 80, 60, 40, 30)
    np.testing.assert_allclose(K2, np.diag([0.5, 0.5, 1.0]) @ K)
    assert K2 is not K and K[0, 0] == 100.0
    # a pixel's area [u, u+1) at full size is [u/2, (u+1)/2) at half size: its centre maps exactly
    X = np.array([[0.13, -0.07, 2.0]])
    uv, _ = project(X, np.eye(3), np.zeros(3), K)
    uv2, _ = project(X, np.eye(3), np.zeros(3), K2)
    np.testing.assert_allclose(uv2, uv * 0.5, atol=1e-12)
    np.testing.assert_allclose(resize_intrinsics(K, 80, 60, 120, 45)[:2], [[150.0, 0, 60.0], [0, 75.0, 22.5]])


@pytest.mark.parametrize("k", [1, 2, 3, 4, -1])
def test_rot90_camera_matches_np_rot90(k):
    """A point's pixel in np.rot90(image, k) is its projection with (K', Rr R, Rr t)."""
    W, H = 7, 5
    K = intrinsics_matrix(10.0, 11.0, 3.2, 2.7)
    K2, Rr, W2, H2 = rot90_camera(K, W, H, k)
    img = np.zeros((H, W), int)
    u, v = 5, 1
    img[v, u] = 1
    turned = np.rot90(img, k)
    assert turned.shape == (H2, W2)
    v2, u2 = np.argwhere(turned == 1)[0]
    # the 3D point seen at the centre of pixel (u, v)
    Xc = np.array([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], 1.0]) * 2.0
    uv, z = project(Xc[None], Rr, np.zeros(3), K2)
    np.testing.assert_allclose(uv[0], [u2 + 0.5, v2 + 0.5], atol=1e-12)
    assert z[0] == pytest.approx(2.0) and is_rotation(Rr, tol=1e-12)
