"""The photometric warp (localize/warp*.py): both solvers converge to the true pose on exact
renders, and every analytic Jacobian equals autograd's in float64."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.autograd.functional import jacobian

from gsplatloc.data.scene import Camera
from gsplatloc.geometry import camera_center, rotation_from_axis_angle, so3_exp_torch
from gsplatloc.localize import warp_gn as GN
from gsplatloc.localize import warp_image as WI
from gsplatloc.localize.warp import WarpConfig, refine
from helpers import pose_errors


def T(a):
    return torch.as_tensor(np.asarray(a), dtype=torch.float32)


@pytest.fixture(scope="module")
def exact_room():
    """The generated room ray-cast at 320x240 and one query pose of its trajectory."""
    from gsplatloc.synthetic import make_room, render_view, trajectory

    room = make_room(0)
    cam = Camera(320, 240, 262.5, 262.5, 160.0, 120.0)
    R, t = trajectory(room, 8, "query", seed=0)[2]
    q, qdepth = render_view(room, R, t, cam)
    return room, cam, R, t, q, qdepth


# (start rotation offset in degrees, start centre offset in metres, tolerance in metres, degrees).
# Measured from these starts (4.1 cm / 1.97 deg for GN, 1.5 cm / 0.41 deg for Adam):
# GN 0.32 mm / 0.0057 deg, Adam 0.40 mm / 0.0095 deg; tolerances about 3x that.
# The paper's Adam (lr 1e-3, 250 steps) is a local refiner: it gets the smaller start error.
WARP_CASES = {
    "gn": ([1.5, -1.0, 0.8], [0.03, -0.02, 0.02], 1.0e-3, 0.015),
    "adam": ([0.3, -0.2, 0.2], [0.01, -0.01, 0.005], 1.2e-3, 0.025),
}


@pytest.mark.parametrize("solver", ["gn", "adam"])
def test_warp_refinement_on_exact_renders(solver, exact_room):
    """Ray-cast reference at a perturbed pose, query at the truth: the warp converges to
    the true pose (centre AND rotation), not just to a lower loss."""
    from gsplatloc.synthetic import render_view

    room, cam, R, t, q, _ = exact_room
    rot_deg, dC, tol_m, tol_deg = WARP_CASES[solver]
    R0 = rotation_from_axis_angle(np.radians(rot_deg)) @ R
    t0 = -R0 @ (camera_center(R, t) + np.array(dC))
    ref, depth = render_view(room, R0, t0, cam)
    res = refine(T(q) / 255, T(ref) / 255, T(depth), torch.ones(240, 320), T(cam.K), T(R0), T(t0),
                 WarpConfig(solver=solver))
    e0 = pose_errors(R0, t0, R, t)
    e1 = pose_errors(res.R, res.t, R, t)
    assert e1[0] < tol_m and e1[1] < tol_deg, (e0, e1)
    # and the objective fell well below the start's (measured: x0.06 GN, x0.35 Adam)
    assert res.loss < 0.5 * res.initial_loss, (res.loss, res.initial_loss)


# ---------------------------------------------------------------------- analytic Jacobians vs autograd

F64 = torch.float64


def _camera_points(n: int, K: torch.Tensor, width: int, height: int, margin: float, seed: int = 0):
    """n camera points [n,3] at depths 1..3 that project at least ``margin`` px inside."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(n, 2, generator=g, dtype=F64) * torch.tensor([width - 2 * margin, height - 2 * margin],
                                                                  dtype=F64) + margin
    z = 1.0 + 2.0 * torch.rand(n, generator=g, dtype=F64)
    return torch.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)


def _left_increment(d: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
    """The solvers' update: the pose left-multiplied by exp(d) with d = (v, w)."""
    dR = so3_exp_torch(d[3:6])
    return dR @ R, dR @ t + d[:3]


K64 = torch.tensor([[50.0, 0, 32.0], [0, 52.0, 24.0], [0, 0, 1]], dtype=F64)
POSE = (so3_exp_torch(torch.tensor([0.01, -0.02, 0.015], dtype=F64)), torch.tensor([0.01, 0.02, -0.01], dtype=F64))


def test_projection_jacobian_matches_autograd():
    X = _camera_points(30, K64, 64, 48, margin=4.0)
    fx, fy = K64[0, 0], K64[1, 1]

    def uv(d):
        Xq = X @ so3_exp_torch(d[3:6]).T + d[:3]
        return torch.stack([fx * Xq[:, 0] / Xq[:, 2] + K64[0, 2], fy * Xq[:, 1] / Xq[:, 2] + K64[1, 2]], -1)

    ref = jacobian(uv, torch.zeros(6, dtype=F64))  # [M,2,6]
    got = GN._projection_jacobian(X, 1.0 / X[:, 2], fx, fy)
    assert got.shape == ref.shape == (30, 2, 6)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("ab", [(0.0, 0.0), (0.1, 0.05)], ids=["unit-gain", "gain-and-bias"])
def test_photometric_jacobian_matches_autograd(ab):
    """d(residual)/d(v, w, log gain, bias) of `_residuals` on a query whose colours are
    linear in the pixel position (so its central-difference gradients are the exact
    derivative of the bilinear sampling), at a pose away from the reference."""
    H, Wd = 48, 64
    yy, xx = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(Wd, dtype=F64), indexing="ij")
    q = torch.stack([0.01 * xx + 0.02 * yy + 0.1, -0.015 * xx + 0.005 * yy + 0.9, 0.003 * xx - 0.01 * yy + 0.5])[None]
    X = _camera_points(40, K64, Wd, H, margin=6.0)
    ref_colours = torch.rand(40, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    level = WI._Level(K64, Wd, H, torch.cat([q, WI._gradients(q)], 1), X, ref_colours)
    Rrel, trel = POSE
    ab = torch.tensor(ab, dtype=F64)
    r, J, ok = GN._residuals(level, Rrel, trel, ab)
    assert bool(ok.all()) and J.shape == (40, 3, 8)

    def residuals(d):
        R, t = _left_increment(d, Rrel, trel)
        return GN._residuals(level, R, t, ab + d[6:8], jacobian=False)[0]

    torch.testing.assert_close(residuals(torch.zeros(8, dtype=F64)), r)
    ref = jacobian(residuals, torch.zeros(8, dtype=F64))
    torch.testing.assert_close(J[..., :6], ref[..., :6], rtol=1e-9, atol=1e-11)  # pose
    torch.testing.assert_close(J[..., 6:], ref[..., 6:], rtol=1e-9, atol=1e-11)  # log gain, bias


# ---------------------------------------------------------------------- compiled kernel vs PyTorch


def _cpp_or_skip():
    from gsplatloc.compiled import cpp_status

    ok, why = cpp_status()
    if not ok:
        pytest.skip(why)


@pytest.mark.parametrize("n_par", [6, 8])
@pytest.mark.parametrize("ab", [(0.0, 0.0), (0.2, -0.1)], ids=["unit-gain", "gain-and-bias"])
def test_compiled_level_terms_match_torch(cpu_target, n_par, ab):
    """The compiled kernel's Huber sum, valid count and normal equations of one level
    equal the PyTorch reference's: a textured random query with its gradients, points
    inside, on and outside the image border and behind the camera, residuals on both
    sides of the Huber threshold."""
    _cpp_or_skip()
    H, Wd = 48, 64
    g = torch.Generator().manual_seed(4)
    q = F.avg_pool2d(torch.rand(1, 3, H + 3, Wd + 3, generator=g, dtype=F64), 4, stride=1)  # [1,3,H,W]
    X = _camera_points(500, K64, Wd, H, margin=-6.0, seed=5)  # some project outside
    X[:7, 2] *= -1.0  # behind the camera
    ref_colours = torch.rand(500, 3, generator=g, dtype=F64)
    level = WI._Level(K64, Wd, H, torch.cat([q, WI._gradients(q)], 1), X, ref_colours)
    pose = (*POSE, torch.tensor(ab, dtype=F64))
    k = 0.1
    for jac in (True, False):
        ref = GN._terms_torch(level, pose, k, n_par, jac)
        got = GN._terms_cpp(level, pose, k, n_par, jac)
        assert 0 < got.n_ok == ref.n_ok < 493  # some points dropped
        assert got.huber_sum == pytest.approx(ref.huber_sum, rel=1e-12)
        if jac:
            assert got.H.shape == (n_par, n_par)
            torch.testing.assert_close(got.H, ref.H, rtol=1e-11, atol=1e-12)
            torch.testing.assert_close(got.g, ref.g, rtol=1e-11, atol=1e-12)
        else:
            assert got.H is None and got.g is None
    r = GN._residuals(level, *pose, jacobian=False)[0]
    assert bool((r.abs() > k).any()) and bool((r.abs() <= k).any())  # both Huber regimes exercised


def test_compiled_level_terms_are_the_same_for_any_thread_count(cpu_target):
    """The kernel sums fixed chunks of pixels and adds the chunks in order: bit for bit
    the same Huber sum and normal equations for 1 to 4 threads (many chunks per thread)."""
    H, Wd = 96, 128
    g = torch.Generator().manual_seed(8)
    q = F.avg_pool2d(torch.rand(1, 3, H + 3, Wd + 3, generator=g, dtype=F64), 4, stride=1)
    X = _camera_points(20000, K64, Wd, H, margin=-4.0, seed=9)
    level = WI._Level(K64, Wd, H, torch.cat([q, WI._gradients(q)], 1), X,
                      torch.rand(20000, 3, generator=g, dtype=F64))
    pose = (*POSE, torch.tensor((0.1, 0.02), dtype=F64))
    n = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3, 4):
            torch.set_num_threads(threads)
            runs.append(GN._terms_cpp(level, pose, 0.1, 8, True))
    finally:
        torch.set_num_threads(n)
    assert runs[0].n_ok > 15000
    for other in runs[1:]:
        assert other.huber_sum == runs[0].huber_sum and other.n_ok == runs[0].n_ok
        assert torch.equal(other.H, runs[0].H) and torch.equal(other.g, runs[0].g)


def test_compiled_warp_reaches_the_torch_warps_pose(exact_room):
    """The whole Gauss-Newton warp with the compiled kernel takes the same steps as with
    the PyTorch reference: same pose to float rounding, same iteration count."""
    _cpp_or_skip()
    from gsplatloc.synthetic import render_view

    room, cam, R, t, q, _ = exact_room
    R0 = rotation_from_axis_angle(np.radians([1.0, -0.6, 0.4])) @ R
    t0 = -R0 @ (camera_center(R, t) + np.array([0.02, -0.015, 0.01]))
    ref, depth = render_view(room, R0, t0, cam)
    args = (T(q) / 255, T(ref) / 255, T(depth), torch.ones(240, 320), T(cam.K), T(R0), T(t0))
    a = refine(*args, WarpConfig(backend="torch"))
    b = refine(*args, WarpConfig(backend="cpp"))
    assert a.iterations == b.iterations > 0
    torch.testing.assert_close(b.R, a.R, rtol=0, atol=1e-6)
    torch.testing.assert_close(b.t, a.t, rtol=0, atol=1e-6)
    assert b.loss == pytest.approx(a.loss, rel=1e-9)
    assert pose_errors(b.R, b.t, R, t)[0] < 1e-3


def test_warp_backend_is_checked():
    with pytest.raises(Exception, match="backend"):
        WarpConfig(backend="numba")


def test_pyramid_levels_are_the_chw_reference():
    """_pyramid's channels-last query levels (built in float64) hold what the CHW reference
    computes: 2 x 2 block means of the previous level (odd sizes cropped) and
    _gradients' central differences, to float64 rounding; the reference pixels are the
    max_pixels strongest-gradient valid ones (topk's set), in raster order."""
    g = torch.Generator().manual_seed(3)
    H, Wd = 123, 161  # odd sizes: the crop on every level
    q = torch.rand(H, Wd, 3, generator=g)
    rgb = torch.rand(H, Wd, 3, generator=g)
    depth = 2.0 + 0.001 * torch.rand(H, Wd, generator=g)
    alpha = torch.ones(H, Wd)
    K = torch.tensor([[150.0, 0, 80.5], [0, 150.0, 61.5], [0, 0, 1]])
    levels = WI._pyramid(q, rgb, depth, alpha, K, 3, torch.float64, max_pixels=2000)[::-1]  # fine to coarse
    ref = q.double().permute(2, 0, 1)[None]
    for i, level in enumerate(levels):
        if i > 0:
            ref = F.avg_pool2d(ref, 2)
        expect = torch.cat([ref, WI._gradients(ref)], dim=1)
        assert level.query.dtype == torch.float64 and level.query.shape == expect.shape
        torch.testing.assert_close(level.query, expect, rtol=0, atol=1e-12)
        assert level.query_hwc.data_ptr() == level.query.data_ptr()  # a view: no copy for the kernel
    # the finest level's pixels: the 2000 strongest |gradient| sums among the valid ones
    r = rgb.permute(2, 0, 1)[None]
    score = WI._gradients(r)[0].abs().sum(0)
    valid = torch.zeros(H, Wd, dtype=torch.bool)
    valid[1:-1, 1:-1] = True
    idx = valid.reshape(-1).nonzero()[:, 0]
    want = idx[score.reshape(-1)[idx].topk(2000).indices].sort().values
    v = (levels[0].X[:, 1] / levels[0].X[:, 2] * K[1, 1] + K[1, 2] - 0.5).round().long()
    u = (levels[0].X[:, 0] / levels[0].X[:, 2] * K[0, 0] + K[0, 2] - 0.5).round().long()
    got = v * Wd + u
    assert torch.equal(got, want)
