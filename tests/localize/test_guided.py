"""Fine's render-and-match: projection of landmarks at a pose (with occlusion by the
rendered surface), pose-guided matching, and Fine on the generated room."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gsplatloc.geometry import rotation_from_axis_angle
from gsplatloc.localize import Localizer, LocalizerConfig
from gsplatloc.localize.guided import guided_matches, project_points
from gsplatloc.mapping import GaussianMap
from gsplatloc.compiled import cpp_status
from helpers import pose_errors

BACKENDS = ["python", pytest.param("cpp", marks=pytest.mark.skipif(not cpp_status()[0],
                                                                   reason="compiled CPU backend unavailable"))]

K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])


def test_project_points_keeps_visible_points_only():
    xyz = np.array([[0.0, 0, 2], [0.1, -0.2, 4], [0, 0, -1], [5, 0, 1], [0.0, 0, 6]])
    idx, uv = project_points(xyz, np.eye(3), np.zeros(3), K, 100, 80)
    assert idx.tolist() == [0, 1, 4]  # behind the camera and outside the image dropped
    np.testing.assert_allclose(uv[1], [50 + 100 * 0.1 / 4, 40 - 100 * 0.2 / 4])
    # a rendered surface at depth 3 everywhere hides the points behind it (5 % tolerance)
    depth = np.full((20, 25), 3.0)
    Kd = K.copy()
    Kd[:2] /= 4
    idx, _ = project_points(xyz, np.eye(3), np.zeros(3), K, 100, 80, depth, Kd)
    assert idx.tolist() == [0]
    # empty render pixels (depth 0) hide nothing
    idx, _ = project_points(xyz, np.eye(3), np.zeros(3), K, 100, 80, np.zeros((20, 25)), Kd)
    assert idx.tolist() == [0, 1, 4]
    # a translated camera: the same point projects where the pinhole model says
    R = rotation_from_axis_angle(np.array([0.0, 0.1, 0.0]))
    t = np.array([0.2, 0.0, 0.5])
    idx, uv = project_points(xyz[:1], R, t, K, 100, 80)
    Xc = R @ xyz[0] + t
    np.testing.assert_allclose(uv[0], (K @ Xc)[:2] / Xc[2])


def _unit(n, d=16, seed=0):
    return F.normalize(torch.randn(n, d, generator=torch.Generator().manual_seed(seed)), dim=-1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_guided_matches_only_look_within_the_radius(backend):
    desc = _unit(3)
    kp_uv = np.array([[10.0, 10], [50, 50], [90, 20]])
    # point 0 = keypoint 0's descriptor 3 px away; point 1 = keypoint 1's descriptor but
    # 30 px away; point 2 near keypoint 1 with a random descriptor
    pt_uv = np.array([[13.0, 10], [80, 50], [51, 50]])
    pt_desc = torch.stack([desc[0], desc[1], _unit(1, seed=5)[0]])
    q, j, s = guided_matches(kp_uv, desc, pt_uv, pt_desc, radius=8.0, min_similarity=0.9, backend=backend)
    assert q.tolist() == [0] and j.tolist() == [0] and s[0] == pytest.approx(1.0, abs=1e-5)
    q, j, _ = guided_matches(kp_uv, desc, pt_uv, pt_desc, radius=40.0, min_similarity=0.9, backend=backend)
    assert sorted(zip(q.tolist(), j.tolist())) == [(0, 0), (1, 1)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_guided_matches_ratio_and_one_to_one(backend):
    base = _unit(1)[0]
    near = F.normalize(base + 0.05 * _unit(1, seed=1)[0], dim=0)
    kp_desc = torch.stack([base, near])
    kp_uv = np.array([[10.0, 10], [12, 10]])
    # one point: both keypoints want it, the more similar one keeps it
    q, j, _ = guided_matches(kp_uv, kp_desc, np.array([[11.0, 10]]), base[None], radius=5.0, min_similarity=0.5,
                             backend=backend)
    assert q.tolist() == [0] and j.tolist() == [0]
    # two nearly identical points: the ratio test rejects the ambiguous keypoint
    pts = torch.stack([base, F.normalize(base + 0.01 * _unit(1, seed=2)[0], dim=0)])
    pt_uv = np.array([[10.0, 11], [10, 9]])
    q, _, _ = guided_matches(kp_uv[1:], kp_desc[1:], pt_uv, pts, radius=5.0, min_similarity=0.5, ratio=0.8,
                             backend=backend)
    assert len(q) == 0
    q, _, _ = guided_matches(kp_uv[1:], kp_desc[1:], pt_uv, pts, radius=5.0, min_similarity=0.5, ratio=None,
                             backend=backend)
    assert len(q) == 1
    e = guided_matches(np.zeros((0, 2)), kp_desc[:0], pt_uv, pts, radius=5.0, backend=backend)
    assert all(len(a) == 0 for a in e)


@pytest.mark.skipif(not cpp_status()[0], reason="compiled CPU backend unavailable")
@pytest.mark.parametrize("radius,n_pts,cands", [(24.0, 45000, 16), (4.0, 45000, 16), (12.0, 3000, 16),
                                                 (30.0, 20000, 3), (7.0, 500, 1), (2000.0, 300, 16)])
def test_compiled_guided_matching_agrees_with_the_kdtree_reference(cpu_target, radius, n_pts, cands):
    """Random keypoints and points over a 640 x 360 image (some keypoints outside it):
    the compiled grid search takes the same candidates and answers as the cKDTree path."""
    rng = np.random.default_rng(int(radius) + n_pts)
    kp_uv = rng.uniform([-30, -30], [670, 390], (2000, 2))
    pt_uv = rng.uniform([0, 0], [640, 360], (n_pts, 2))
    kp_desc, pt_desc = _unit(2000, 64, 1), _unit(n_pts, 64, 2)
    # a share of the keypoints have a true point nearby, the rest only random ones
    n = min(600, n_pts // 2)
    true = rng.choice(n_pts, n, replace=False)
    kp_uv[:n] = pt_uv[true] + rng.normal(0, min(radius, 20.0) / 4, (n, 2))
    kp_desc[:n] = F.normalize(pt_desc[true] + 0.4 * _unit(n, 64, 3), dim=-1)
    for kw in ({"min_similarity": 0.5}, {"min_similarity": -1.0}, {"min_similarity": 0.3, "ratio": 0.9}):
        a = guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, radius, cands, backend="python", **kw)
        b = guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, radius, cands, backend="cpp", **kw)
        assert len(a[0]) > 0
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_allclose(a[2], b[2], atol=1e-6)


@pytest.mark.skipif(not cpp_status()[0], reason="compiled CPU backend unavailable")
def test_compiled_guided_matching_is_the_same_for_any_thread_count(cpu_target):
    """Each keypoint's search runs alone (no sum across threads): bit for bit the same
    answers for 1 to 4 threads."""
    rng = np.random.default_rng(11)
    kp_uv, pt_uv = rng.uniform(0, 200, (3000, 2)), rng.uniform(0, 200, (8000, 2))
    kp_desc, pt_desc = _unit(3000, 64, 12), _unit(8000, 64, 13)
    n = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3, 4):
            torch.set_num_threads(threads)
            runs.append(guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, 9.0, 16, min_similarity=-1.0,
                                       backend="cpp"))
    finally:
        torch.set_num_threads(n)
    assert len(runs[0][0]) > 1000
    for other in runs[1:]:
        for x, y in zip(runs[0], other):
            np.testing.assert_array_equal(x, y)


@pytest.mark.skipif(not cpp_status()[0], reason="compiled CPU backend unavailable")
def test_compiled_guided_matching_skips_non_finite_pixels(cpu_target):
    rng = np.random.default_rng(7)
    kp_uv = rng.uniform(0, 100, (300, 2))
    pt_uv = rng.uniform(0, 100, (500, 2))
    kp_desc, pt_desc = _unit(300, 16, 8), _unit(500, 16, 9)
    bad = np.zeros(500, bool)
    bad[::7] = True
    pt_bad = pt_uv.copy()
    pt_bad[bad] = [np.nan, np.inf]
    kp_bad = kp_uv.copy()
    kp_bad[:5] = np.nan
    q, j, s = guided_matches(kp_bad, kp_desc, pt_bad, pt_desc, 10.0, min_similarity=-1.0, backend="cpp")
    keep = np.nonzero(~bad)[0]
    q2, j2, s2 = guided_matches(kp_uv[5:], kp_desc[5:], pt_uv[keep], pt_desc[torch.from_numpy(keep)], 10.0,
                                min_similarity=-1.0, backend="cpp")
    assert len(q) > 100
    np.testing.assert_array_equal(q, q2 + 5)
    np.testing.assert_array_equal(j, keep[j2])
    none = guided_matches(kp_uv, kp_desc, np.full((4, 2), np.nan), pt_desc[:4], 10.0, backend="cpp")
    assert all(len(a) == 0 for a in none)


def test_guided_matching_backend_errors():
    d = _unit(2)
    with pytest.raises(ValueError, match="backend"):
        guided_matches(np.zeros((2, 2)), d, np.zeros((2, 2)), d, 5.0, backend="torch")
    if cpp_status()[0]:
        with pytest.raises(ValueError, match="float32"):
            guided_matches(np.zeros((2, 2)), d.double(), np.zeros((2, 2)), d.double(), 5.0, backend="cpp")


def _perturbed(f, rng, cm=5.0, deg=1.0):
    a, d = rng.normal(size=3), rng.normal(size=3)
    C = f.center + d / np.linalg.norm(d) * cm / 100
    R = rotation_from_axis_angle(a / np.linalg.norm(a) * np.radians(deg)) @ f.R
    return R, -R @ C


def _check_warp_gate(d: dict, gated: bool) -> None:
    """What Fine's warp gate recorded in one result's diagnostics ``d`` is what it decides:
    ungated (feature matching, fine_warp "on"), no gate ran; gated, the query no sharper
    than the map's render is warped as by Base, else the warp is skipped below the PSNR
    limit minus its margin or kept where the aligned render reaches the limit."""
    from gsplatloc.localize import refine

    if not gated:
        assert "warp_sharpness_ratio" not in d and "fine_warp_kept" not in d, d.keys()
    elif d["warp_sharpness_ratio"] <= refine.FINE_WARP_MAX_SHARPNESS:
        assert "fine_warp_kept" not in d and "warp_psnr_before" not in d and "warp_loss" in d, d.keys()
    elif d.get("fine_warp_skipped"):
        assert d["fine_warp_kept"] is False and "warp_loss" not in d
        assert d["warp_psnr_before"] < refine.FINE_WARP_MIN_PSNR - refine.FINE_WARP_SKIP_MARGIN
    else:
        assert d["fine_warp_kept"] is (d["warp_psnr"] >= refine.FINE_WARP_MIN_PSNR), d


def test_fine_against_landmarks_refines_a_perturbed_pose(room_map, room_scene):
    """From the truth moved 5 cm / 1 deg: Fine (landmarks, warp kept where the aligned
    render explains the query) ends near the truth; the paper's feature-map Fine too."""
    gm = room_map[0]
    rng = np.random.default_rng(0)
    priors = [_perturbed(f, rng) for f in room_scene.queries]
    auto = Localizer(gm, "cpu")
    feats = Localizer(gm, "cpu", LocalizerConfig(fine_matching="features"))
    errs = {"auto": [], "features": []}
    for f, prior in zip(room_scene.queries, priors):
        for name, loc in (("auto", auto), ("features", feats)):
            r = loc.localize(f.load_image(), f.camera.K, variant="fine", prior=prior)
            assert r.localized
            assert r.diagnostics["fine_matching"] == ("landmarks" if name == "auto" else "features")
            errs[name].append(pose_errors(r.R, r.t, f.R, f.t))
            _check_warp_gate(r.diagnostics, gated=name == "auto" and r.diagnostics.get("fine_matches") is not None)
    # medians over the 6 queries from the 5 cm / 1 deg start, 14 builds (seeds 0-1 x
    # scalar/avx2/avx512, seed 2 x avx512; 1-2 threads)
    # (benchmarks/trained_map_margins.py "fine_from_perturbed"): auto 0.71-1.29 cm /
    # 0.097-0.238 deg, features 0.77-1.43 cm / 0.143-0.321 deg; limits 3 cm / 0.55 deg
    for name, e in errs.items():
        t, rot = np.median([x[0] for x in e]), np.median([x[1] for x in e])
        assert t < 0.03 and rot < 0.55, (name, t, rot)


def test_fine_without_landmarks_matches_rendered_features(room_map):
    gm = room_map[0]
    plain = GaussianMap(**gm.tensors(), meta=dict(gm.meta))
    assert Localizer(plain, "cpu").fine_matching == "features"
    assert Localizer(gm, "cpu").fine_matching == "landmarks"
    loc = Localizer(plain, "cpu", LocalizerConfig(fine_matching="landmarks"))
    with pytest.raises(Exception, match="no landmarks"):
        loc.fine(None, np.eye(3), np.zeros(3), K, 100, 80, None, {})


def test_fine_skips_the_warp_its_gate_would_undo(room_scene, room_map, monkeypatch):
    """``fine_warp="auto"`` scores the render at Fine's matched pose first: below
    FINE_WARP_MIN_PSNR - FINE_WARP_SKIP_MARGIN the warp is skipped and the matched pose
    kept -- the pose the gate gives after a warp it undoes; above, the warp runs. (The
    sharpness gate, which warps the room's sharp queries before any PSNR test, and the mean
    with Base's pose are off here: test_localize.py tests them.)"""
    import math

    from gsplatloc.localize import refine

    gm = room_map[0]
    f = room_scene.queries[1]
    img, Kq = f.load_image(), f.camera.K
    loc = Localizer(gm, "cpu", LocalizerConfig(fine_mean_with_base=False))
    monkeypatch.setattr(refine, "FINE_WARP_MAX_SHARPNESS", 0.0)  # no query passes the sharpness gate

    def fine(**constants):
        for name, value in {"FINE_WARP_SKIP_MARGIN": 1.5, **constants}.items():
            monkeypatch.setattr(refine, name, value)
        return loc.localize(img, Kq, variant="fine")

    skipped = fine(FINE_WARP_MIN_PSNR=100.0)  # no render explains a query at 100 dB
    d = skipped.diagnostics
    assert d["fine_warp_skipped"] and not d["fine_warp_kept"] and "warp_psnr" not in d
    assert "warp_iterations" not in d  # the warp did not run
    assert d["warp_psnr_before"] < 100.0 - 1.5
    np.testing.assert_allclose(skipped.R, d["fine_pose"][0])
    np.testing.assert_allclose(skipped.t, d["fine_pose"][1])
    undone = fine(FINE_WARP_MIN_PSNR=100.0, FINE_WARP_SKIP_MARGIN=math.inf)  # warp, then gate
    assert "warp_iterations" in undone.diagnostics and not undone.diagnostics["fine_warp_kept"]
    np.testing.assert_allclose(undone.R, skipped.R)
    np.testing.assert_allclose(undone.t, skipped.t)
    kept = fine(FINE_WARP_MIN_PSNR=0.0)  # every aligned render passes: warped and kept
    assert kept.diagnostics["fine_warp_kept"] and not kept.diagnostics.get("fine_warp_skipped")
    assert kept.diagnostics["warp_psnr"] >= kept.diagnostics["warp_psnr_before"] - 1.0
    assert not np.allclose(kept.t, skipped.t)


def test_shift_bound_of_the_occlusion_depth():
    from gsplatloc.localize.fine import _shift_px

    depth = np.full((20, 25), 2.0)
    depth[:2] = 0.0  # empty pixels do not count
    R = np.eye(3)
    assert _shift_px((R, np.zeros(3)), (R, np.zeros(3)), K, depth) == 0.0
    # 0.01 rad: f 0.01 = 1 px; a 2 cm centre shift at depth 2: f 0.02 / 2 = 1 px
    Rb = rotation_from_axis_angle(np.array([0.0, 0.01, 0.0]))
    assert _shift_px((R, np.zeros(3)), (Rb, np.zeros(3)), K, depth) == pytest.approx(1.0, rel=1e-6)
    assert _shift_px((R, np.zeros(3)), (R, np.array([0.02, 0, 0])), K, depth) == pytest.approx(1.0, rel=1e-6)
    # the nearer surface counts: a tenth of the pixels at depth 1 doubles the translation part
    depth[2:5] = 1.0
    assert _shift_px((R, np.zeros(3)), (R, np.array([0.02, 0, 0])), K, depth) == pytest.approx(2.0, rel=1e-6)
    assert _shift_px((R, np.zeros(3)), (R, np.zeros(3)), K, np.zeros((4, 4))) == float("inf")


def test_fine_reuses_the_occlusion_depth_as_configured(room_map, room_scene, monkeypatch):
    """FINE_DEPTH_REUSE_PX = 0 re-renders at every step; a bound no step reaches reuses the
    first render at every later step (and on the room, where a 2 cm move hides or shows
    few landmarks, ends within a few millimetres of re-rendering: 1.4 mm on seed 0); the
    default is in between."""
    gm = room_map[0]
    f = room_scene.queries[0]
    img = f.load_image()
    prior = _perturbed(f, np.random.default_rng(3), cm=2.0, deg=0.5)
    from gsplatloc.localize import fine

    loc = Localizer(gm, "cpu", LocalizerConfig(fine_warp="off"))
    default_px = fine.FINE_DEPTH_REUSE_PX
    runs = {}
    for px in (0.0, 1e9, default_px):
        monkeypatch.setattr(fine, "FINE_DEPTH_REUSE_PX", px)
        r = loc.localize(img, f.camera.K, variant="fine", prior=prior)
        assert r.localized
        runs[px] = (r.diagnostics["fine_depth_reused"], r.diagnostics["fine_iterations"],
                    pose_errors(r.R, r.t, f.R, f.t))
    assert runs[0.0][0] == 0
    assert runs[1e9][1] >= 2 and runs[1e9][0] == runs[1e9][1] - 1
    default = runs[default_px]
    assert 0 <= default[0] <= default[1] - 1
    assert abs(runs[1e9][2][0] - runs[0.0][2][0]) < 5e-3, runs
