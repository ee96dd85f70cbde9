"""Localization on the generated room: Coarse recovers known poses, Base and Fine refine
them, bad queries are reported as not localized, a prior is refined back to the truth."""
import json

import numpy as np
import pytest

from gsplatloc.errors import GsplatlocError
from gsplatloc.geometry import rotation_from_axis_angle
from helpers import pose_errors

# Limits on the session map (conftest: 400 iterations on the 256x192 room), medians over its
# 6 queries: each at least 10 % beyond the worst of 14 builds (seeds 0-1 x scalar/avx2/avx512
# and seed 2 x avx512, 1-2 threads each),
# measured by benchmarks/trained_map_margins.py (ranges at each assert; the builds and their
# min / max: benchmarks/results/cpu/trained_map_margins*.json).


@pytest.fixture(scope="module")
def room_report(room_evaluation):
    """evaluate() of Coarse, Base and Fine on the room (the session's one run)."""
    return room_evaluation[0]


def test_coarse_recovers_known_poses(room_report):
    b = room_report["variants"]["coarse"]
    # the 14 builds: localized 4-6 of 6; limit 3
    assert b["num_queries"] == 6 and b["num_localized"] >= 3, b["num_localized"]
    # 1.37-4.07 cm / 0.27-0.84 deg; limits 12 / 3 (a few percent of the 5 m room)
    assert b["median_translation_cm"] < 12.0, b["median_translation_cm"]
    assert b["median_rotation_deg"] < 3.0, b["median_rotation_deg"]
    # recall 10 cm / 5 deg 4-6 of 6; limit 3
    assert b["recall"]["10cm_5deg"] >= 0.5


def test_base_and_fine_refine_coarse(room_report):
    v = room_report["variants"]
    c, b, f = (v[k]["median_translation_cm"] for k in ("coarse", "base", "fine"))
    # the 14 builds: Coarse 1.37-4.07 cm, Base / Coarse 0.19-0.84,
    # Fine / Coarse 0.19-0.76; limits 0.95 and 0.85
    assert b < 0.95 * c, (c, b)
    assert f < 0.85 * c, (c, f)
    # rotation: Base / Coarse 0.18-0.66, Fine / Coarse 0.17-0.56; limit 1
    assert v["base"]["median_rotation_deg"] < v["coarse"]["median_rotation_deg"]
    assert v["fine"]["median_rotation_deg"] < v["coarse"]["median_rotation_deg"]
    # the 14 builds: Base 0.67-1.16 cm / 0.087-0.207 deg, Fine
    # 0.62-1.12 / 0.075-0.216; limits 3 cm, 0.6 / 0.45 deg
    assert b < 3.0 and f < 3.0, (b, f)
    assert v["base"]["median_rotation_deg"] < 0.6 and v["fine"]["median_rotation_deg"] < 0.45
    # 2 cm / 2 deg recall: Base 4-6 of 6, Fine 4-6 (the 14 builds); limit 3
    assert v["base"]["recall"]["2cm_2deg"] >= 3 / 6 and v["fine"]["recall"]["2cm_2deg"] >= 3 / 6


def test_report_contract(room_report):
    assert set(room_report) == {"scene", "map", "device", "variants"}
    for block in room_report["variants"].values():
        assert set(block) >= {"num_queries", "num_localized", "median_translation_cm", "median_rotation_deg",
                              "recall", "timing_s", "per_query"}
        assert set(block["recall"]) == {"10cm_5deg", "5cm_5deg", "2cm_2deg", "1cm_1deg"}
        assert set(block["timing_s"]) == {"features", "matching", "pnp", "render", "refine", "total"}
        for q in block["per_query"]:
            assert set(q) >= {"name", "translation_cm", "rotation_deg", "localized", "num_inliers", "time_s"}
    json.dumps(room_report)


def test_random_noise_query_is_not_localized(room_localizer, room_scene):
    f = room_scene.queries[0]
    noise = np.random.default_rng(0).integers(0, 256, (f.camera.height, f.camera.width, 3), dtype=np.uint8)
    for variant in ("coarse", "base", "fine"):
        res = room_localizer.localize(noise, f.camera.K, variant=variant)
        assert not res.localized and res.R is None and res.t is None
        assert any(w in res.reason for w in ("inlier", "keypoints", "matches", "verification")), res.reason


def test_blank_query_is_not_localized(room_localizer, room_scene):
    f = room_scene.queries[0]
    res = room_localizer.localize(np.full((f.camera.height, f.camera.width, 3), 128, np.uint8), f.camera.K)
    assert not res.localized and "keypoints" in res.reason


def prior_refinements(localizer, scene, n: int = 3) -> list:
    """Base from a prior 8 cm / 2.5 deg off the truth (random directions, seed 1) for the
    first n queries: [(start error, result)] with errors (m, deg) or None if not localized
    (also benchmarks/trained_map_margins.py)."""
    rng = np.random.default_rng(1)
    out = []
    for f in scene.queries[:n]:
        axis = rng.normal(size=3)
        dR = rotation_from_axis_angle(axis / np.linalg.norm(axis) * np.radians(2.5))
        R0 = dR @ f.R
        d = rng.normal(size=3)
        C0 = f.center + d / np.linalg.norm(d) * 0.08
        prior = (R0, -R0 @ C0)
        res = localizer.localize(f.load_image(), f.camera.K, variant="base", prior=prior)
        out.append((pose_errors(*prior, f.R, f.t), pose_errors(res.R, res.t, f.R, f.t) if res.localized else None))
    return out


def test_prior_is_refined_back_to_the_truth(room_localizer, room_scene):
    """8 cm / 2.5 deg off: each query ends well inside its start (< 0.5x), the median near
    the truth. The 14 builds (benchmarks/trained_map_margins.py "prior"): per query at most
    0.31x / 0.19x the start (2.45 cm / 0.46 deg), medians 0.75-1.39 cm /
    0.111-0.243 deg; limits 0.5x, 2.5 cm / 0.4 deg."""
    errors = []
    for e0, e1 in prior_refinements(room_localizer, room_scene):
        assert e1 is not None
        assert e1[0] < 0.5 * e0[0] and e1[1] < 0.5 * e0[1], (e0, e1)
        errors.append(e1)
    med = np.median(np.array(errors), axis=0)
    assert med[0] < 0.025 and med[1] < 0.4, errors


def test_wrong_intrinsics_are_a_clear_error(room_localizer, room_scene):
    f = room_scene.queries[0]
    K = f.camera.K.copy()
    K[0, 2] = 5000.0
    with pytest.raises(GsplatlocError, match="principal point"):
        room_localizer.localize(f.load_image(), K)
    with pytest.raises(GsplatlocError, match="variant"):
        room_localizer.localize(f.load_image(), f.camera.K, variant="nope")


def test_query_with_other_intrinsics(room_localizer, room_localized, room_scene):
    """A query from a different camera (cropped and zoomed: other focal, principal point and
    size) localizes with its own K near the truth as the original image with the original K
    does; with the original K instead of its own it lands far off: the K given is the one
    used. The 14 builds (benchmarks/trained_map_margins.py "other_intrinsics"): the original
    0.50-1.27 cm / 0.063-0.232 deg, the crop 0.37-3.67 cm / 0.094-0.673 deg (limits 3 and
    4.5 cm, 0.8 deg), with the wrong K 66-68 cm off where localized (6 of the builds; limit 10 cm)."""
    import cv2

    f = room_scene.queries[2]
    img = f.load_image()
    H, W = img.shape[:2]
    x0, y0, x1, y1 = 20, 12, W - 28, H - 20  # off-centre crop
    crop = img[y0:y1, x0:x1]
    s = 1.3
    zoom = cv2.resize(crop, (round(crop.shape[1] * s), round(crop.shape[0] * s)), interpolation=cv2.INTER_LINEAR)
    K = f.camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    K[0] *= zoom.shape[1] / crop.shape[1]
    K[1] *= zoom.shape[0] / crop.shape[0]
    base = room_localized(f, "base")
    other = room_localizer.localize(zoom, K, variant="base")
    assert base.localized and other.localized, (base.reason, other.reason)
    e_base = pose_errors(base.R, base.t, f.R, f.t)
    e_other = pose_errors(other.R, other.t, f.R, f.t)
    assert e_base[0] < 0.03 and e_base[1] < 0.8, e_base
    assert e_other[0] < 0.045 and e_other[1] < 0.8, (e_base, e_other)
    wrong = room_localizer.localize(zoom, f.camera.K, variant="base")
    assert not wrong.localized or pose_errors(wrong.R, wrong.t, f.R, f.t)[0] > 0.1


def test_sharpness_ratio_sees_noise_and_blur_not_exposure(room_localizer, room_scene):
    """Localizer.sharpness_ratio (Fine's sharpness gate): a query rendered by the ray caster
    against the map's render at the true pose; added sensor noise raises the ratio, a blur
    lowers it, a gain and bias leave it, and so does a small misalignment."""
    import torch

    import torch.nn.functional as F

    from gsplatloc.localize.result import StageTimer

    loc = room_localizer
    f = room_scene.queries[0]
    img = torch.as_tensor(f.load_image(), dtype=torch.float32) / 255
    h, w = img.shape[:2]
    timer = StageTimer(torch.device("cpu"))

    def ratio(q, R=f.R, t=f.t):
        ref = loc.warp_reference(q, R, t, f.camera.K, w, h, timer)
        return loc.sharpness_ratio(ref[0], ref)

    r0 = ratio(img)
    noisy = (img + 0.05 * torch.randn(img.shape, generator=torch.Generator().manual_seed(0))).clamp(0, 1)
    assert ratio(noisy) > 1.5 * r0, (ratio(noisy), r0)
    blurred = F.avg_pool2d(img.permute(2, 0, 1)[None], 3, stride=1, padding=1, count_include_pad=False)[0]
    blurred = blurred.permute(1, 2, 0).contiguous()
    assert ratio(blurred) < 0.7 * r0, (ratio(blurred), r0)
    assert abs(ratio(0.7 * img + 0.1) / r0 - 1) < 0.02
    R1 = rotation_from_axis_angle(np.radians([0.3, -0.2, 0.2])) @ f.R
    assert abs(ratio(img, R1, f.t) / r0 - 1) < 0.15, (ratio(img, R1, f.t), r0)


def test_fine_warp_sharpness_gate(room_localizer, room_scene, monkeypatch):
    """FINE_WARP_MAX_SHARPNESS: with a limit every query's ratio meets, Fine keeps its warp
    (as Base does); with 0 the PSNR gate alone decides."""
    from gsplatloc.localize import refine

    f = room_scene.queries[1]
    img = f.load_image()
    for limit, always in ((1e6, True), (0.0, False)):
        monkeypatch.setattr(refine, "FINE_WARP_MAX_SHARPNESS", limit)
        d = room_localizer.localize(img, f.camera.K, variant="fine").diagnostics
        assert np.isfinite(d["warp_sharpness_ratio"]) and d["warp_sharpness_ratio"] > 0
        if always:
            assert "fine_warp_kept" not in d and "warp_psnr_before" not in d and "warp_loss" in d, d.keys()
        elif d.get("fine_warp_skipped"):  # the PSNR at Fine's pose is already far below the limit
            assert d["fine_warp_kept"] is False and "warp_loss" not in d
            assert d["warp_psnr_before"] < refine.FINE_WARP_MIN_PSNR - refine.FINE_WARP_SKIP_MARGIN, d
        else:  # warped, and kept where the aligned render reaches the limit
            assert d["warp_psnr_before"] >= refine.FINE_WARP_MIN_PSNR - refine.FINE_WARP_SKIP_MARGIN, d
            assert "warp_loss" in d and d["fine_warp_kept"] is (d["warp_psnr"] >= refine.FINE_WARP_MIN_PSNR), d


def test_mean_pose_is_the_midpoint():
    """_mean_pose: the centres' midpoint, and for two rotations about one axis the rotation
    halfway between them."""
    from gsplatloc.geometry import camera_center, rotation_angle_deg
    from gsplatloc.localize.refine import _mean_pose

    axis = np.array([0.2, -0.5, 0.84])
    axis /= np.linalg.norm(axis)
    Ra, Rb = rotation_from_axis_angle(0.1 * axis), rotation_from_axis_angle(0.5 * axis)
    Ca, Cb = np.array([1.0, 2.0, 3.0]), np.array([1.2, 1.8, 3.4])
    R, t = _mean_pose((Ra, -Ra @ Ca), (Rb, -Rb @ Cb))
    np.testing.assert_allclose(camera_center(R, t), 0.5 * (Ca + Cb), atol=1e-12)
    np.testing.assert_allclose(R, rotation_from_axis_angle(0.3 * axis), atol=1e-12)
    assert rotation_angle_deg(R, Ra) == pytest.approx(rotation_angle_deg(R, Rb), abs=1e-9)


def test_fine_is_the_mean_of_its_pose_and_bases(room_localizer, room_scene, monkeypatch):
    """fine_mean_with_base: Fine's pose is the mean of the pose Fine gives without it and of
    Base's (the same warp from the Coarse pose, run once more for Fine)."""
    import dataclasses

    from gsplatloc.localize import Localizer, refine
    from gsplatloc.localize.refine import _mean_pose

    f = room_scene.queries[2]
    img = f.load_image()
    run, warps = {}, {}
    real_warp = refine.WarpStage.warp

    def counted(self, *a, **kw):
        warps[on] += 1
        return real_warp(self, *a, **kw)

    monkeypatch.setattr(refine.WarpStage, "warp", counted)
    for on in (True, False):
        cfg = dataclasses.replace(room_localizer.config, fine_mean_with_base=on)
        warps[on] = 0
        run[on] = Localizer(room_localizer.map, device="cpu", config=cfg).localize_variants(
            img, f.camera.K, ("base", "fine"))
    d = run[True]["fine"].diagnostics
    np.testing.assert_allclose(d["fine_base_pose"][0], run[True]["base"].R, atol=1e-6)
    np.testing.assert_allclose(d["fine_base_pose"][1], run[True]["base"].t, atol=1e-6)
    R, t = _mean_pose((run[False]["fine"].R, run[False]["fine"].t), (run[True]["base"].R, run[True]["base"].t))
    np.testing.assert_allclose(run[True]["fine"].R, R, atol=1e-6)
    np.testing.assert_allclose(run[True]["fine"].t, t, atol=1e-6)
    assert "fine_base_pose" not in run[False]["fine"].diagnostics
    assert warps[True] == warps[False] + 1 and warps[False] >= 1, warps  # the extra warp is Fine's


def test_mean_pose_of_three():
    """_mean_pose of three poses: the centres' centroid; three rotations about one axis at
    0.1, 0.3, 0.8 rad give the rotation about it by the chordal mean's angle (mean of
    cos / sin), which for these is within 1e-3 rad of the arithmetic mean 0.4."""
    from gsplatloc.geometry import camera_center
    from gsplatloc.localize.refine import _mean_pose

    axis = np.array([0.6, 0.0, 0.8])
    angles = (0.1, 0.3, 0.8)
    Cs = [np.array([1.0, 2.0, 3.0]), np.array([1.3, 1.7, 3.1]), np.array([0.8, 2.3, 2.6])]
    poses = [(rotation_from_axis_angle(a * axis), -rotation_from_axis_angle(a * axis) @ C) for a, C in zip(angles, Cs)]
    R, t = _mean_pose(*poses)
    np.testing.assert_allclose(camera_center(R, t), np.mean(Cs, 0), atol=1e-12)
    chordal = np.arctan2(np.mean(np.sin(angles)), np.mean(np.cos(angles)))
    np.testing.assert_allclose(R, rotation_from_axis_angle(chordal * axis), atol=1e-12)
    assert abs(chordal - 0.4) < 1e-2


def test_fine_mean_takes_coarse_where_the_photometry_is_not_trusted(room_localizer, room_scene, monkeypatch):
    """COARSE_JOIN_DISTANCE_RATIO: where Fine's own warp is gated off (here by a PSNR limit
    no render reaches) and Coarse agrees (an agreement limit it meets), Fine's pose is the
    mean of Fine's own pose, Base's and Coarse's; with a limit it misses (never, or 0), of
    the first two; where the warp is kept (a PSNR limit every render reaches), of two."""
    import dataclasses
    import math

    from gsplatloc.localize import Localizer, refine
    from gsplatloc.localize.refine import _mean_pose

    f = room_scene.queries[2]
    img = f.load_image()
    variants = ("coarse", "base", "fine")
    gated = {"FINE_WARP_MAX_SHARPNESS": 0.0, "FINE_WARP_MIN_PSNR": 99.0, "FINE_WARP_SKIP_MARGIN": math.inf,
             "COARSE_JOIN_DISTANCE_RATIO": 1e9}
    own = Localizer(room_localizer.map, device="cpu",
                    config=dataclasses.replace(room_localizer.config, fine_mean_with_base=False))
    run = {}
    for key, changes, loc in (("three", gated, room_localizer),
                              ("two", {**gated, "COARSE_JOIN_DISTANCE_RATIO": -math.inf}, room_localizer),
                              ("disagree", {**gated, "COARSE_JOIN_DISTANCE_RATIO": 0.0}, room_localizer),
                              ("own", gated, own),
                              ("kept", {**gated, "FINE_WARP_MIN_PSNR": 0.0}, room_localizer)):
        for name, value in changes.items():
            monkeypatch.setattr(refine, name, value)
        run[key] = loc.localize_variants(img, f.camera.K, variants)
    assert run["three"]["fine"].diagnostics["fine_warp_kept"] is False
    assert run["three"]["fine"].diagnostics["fine_mean_of"] == 3
    assert run["two"]["fine"].diagnostics["fine_mean_of"] == 2
    offset = run["three"]["fine"].diagnostics["fine_coarse_offset"]
    assert np.isfinite(offset) and offset > 0
    assert run["disagree"]["fine"].diagnostics["fine_mean_of"] == 2
    np.testing.assert_allclose(run["disagree"]["fine"].t, run["two"]["fine"].t, atol=1e-9)
    assert run["kept"]["fine"].diagnostics["fine_warp_kept"] is True
    assert run["kept"]["fine"].diagnostics["fine_mean_of"] == 2
    own, base, coarse = run["own"]["fine"], run["three"]["base"], run["three"]["coarse"]
    for key, poses in (("three", [own, base, coarse]), ("two", [own, base])):
        R, t = _mean_pose(*((p.R, p.t) for p in poses))
        np.testing.assert_allclose(run[key]["fine"].R, R, atol=1e-6)
        np.testing.assert_allclose(run[key]["fine"].t, t, atol=1e-6)
    assert not np.allclose(run["three"]["fine"].t, run["two"]["fine"].t, atol=1e-6)


def test_coarse_threshold_widens_with_the_keypoint_noise(room_localizer, room_scene, monkeypatch):
    """LANDMARK_NOISE_THRESHOLD: Coarse re-solves at that many times its inliers' noise
    sigma where that exceeds the tight landmark threshold (capped at pnp.max_reproj_error);
    with a factor the noise never reaches, the tight threshold stays."""
    from gsplatloc.localize import coarse

    f = room_scene.queries[0]
    img = f.load_image()
    d = {}
    for key, k in (("wide", 100.0), ("tight", 0.01)):
        monkeypatch.setattr(coarse, "LANDMARK_NOISE_THRESHOLD", k)
        r = room_localizer.localize(img, f.camera.K, variant="coarse")
        assert r.localized
        d[key] = r
    sigma = d["wide"].diagnostics["coarse_noise_px"]
    assert 0 < sigma < coarse.LANDMARK_REPROJ_ERROR
    assert d["wide"].diagnostics["coarse_reproj_error"] == room_localizer.config.pnp.max_reproj_error
    assert d["wide"].num_inliers > d["tight"].num_inliers
    assert "coarse_reproj_error" not in d["tight"].diagnostics
