"""Localization on the generated room: Coarse recovers known poses, Base and Fine refine
them, bad queries are reported as not localized, a prior is refined back to the truth."""
import json

import numpy as np
import pytest
import torch

from gsplatloc.errors import GsplatlocError
from gsplatloc.evaluation.evaluate import evaluate
from gsplatloc.evaluation.metrics import pose_error
from gsplatloc.geometry import camera_center, rotation_from_axis_angle
from gsplatloc.localize import PnPConfig, solve_pnp
from gsplatloc.localize.warp import WarpConfig, refine
from gsplatloc.data.scene import Camera


@pytest.fixture(scope="module")
def room_report(room_localizer, room_scene):
    return evaluate(room_localizer, room_scene, ("coarse", "base", "fine"), progress=False)


def test_coarse_recovers_known_poses(room_report):
    b = room_report["variants"]["coarse"]
    assert b["num_localized"] == b["num_queries"] == 6
    # within a few percent of the 5 m room
    assert b["median_translation_cm"] < 12.0, b["median_translation_cm"]
    assert b["median_rotation_deg"] < 2.0
    assert b["recall"]["10cm_5deg"] >= 0.5


def test_base_and_fine_refine_coarse(room_report):
    v = room_report["variants"]
    c, b, f = (v[k]["median_translation_cm"] for k in ("coarse", "base", "fine"))
    assert b < 0.5 * c, (c, b)
    assert f < 0.5 * c, (c, f)
    assert v["base"]["median_rotation_deg"] < v["coarse"]["median_rotation_deg"]
    assert v["fine"]["median_rotation_deg"] < v["coarse"]["median_rotation_deg"]
    assert b < 3.0 and f < 3.0  # centimetres on a 256x192 image of a 5 m room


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


def test_prior_is_refined_back_to_the_truth(room_localizer, room_scene):
    rng = np.random.default_rng(1)
    for f in room_scene.queries[:3]:
        axis = rng.normal(size=3)
        dR = rotation_from_axis_angle(axis / np.linalg.norm(axis) * np.radians(2.5))
        R0 = dR @ f.R
        d = rng.normal(size=3)
        C0 = f.center + d / np.linalg.norm(d) * 0.08
        prior = (R0, -R0 @ C0)
        e0 = pose_error(*prior, f.R, f.t)
        res = room_localizer.localize(f.load_image(), f.camera.K, variant="base", prior=prior)
        assert res.localized
        e1 = pose_error(res.R, res.t, f.R, f.t)
        assert e1[0] < 0.4 * e0[0] and e1[1] < 0.4 * e0[1], (e0, e1)  # 8 cm / 2.5 deg -> < 3.2 cm / 1 deg


def test_wrong_intrinsics_are_a_clear_error(room_localizer, room_scene):
    f = room_scene.queries[0]
    K = f.camera.K.copy()
    K[0, 2] = 5000.0
    with pytest.raises(GsplatlocError, match="principal point"):
        room_localizer.localize(f.load_image(), K)
    with pytest.raises(GsplatlocError, match="variant"):
        room_localizer.localize(f.load_image(), f.camera.K, variant="nope")


def test_pnp_too_few_inliers():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    rng = np.random.default_rng(0)
    res = solve_pnp(rng.random((10, 2)) * 100, rng.random((10, 3)) + [0, 0, 3], K, 100, 100)
    assert not res.success and "too few" in res.reason
    res = solve_pnp(rng.random((300, 2)) * 100, rng.random((300, 3)) + [0, 0, 3], K, 100, 100,
                    PnPConfig(max_reproj_error=1.0))
    assert not res.success and res.num_inliers < 20


def test_pnp_recovers_exact_pose():
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    rng = np.random.default_rng(0)
    R = rotation_from_axis_angle([0.1, -0.2, 0.05])
    t = np.array([0.1, 0.2, 0.3])
    X = rng.random((200, 3)) * [2, 2, 1] + [-1, -1, 3]
    Xc = X @ R.T + t
    x = (Xc[:, :2] / Xc[:, 2:]) * 300 + [160, 120]
    x[:60] = rng.random((60, 2)) * [320, 240]  # 30% outliers
    res = solve_pnp(x, X, K, 320, 240)
    assert res.success and res.num_inliers >= 140
    assert pose_error(res.R, res.t, R, t)[0] < 1e-6


@pytest.mark.parametrize("solver", ["gn", "adam"])
def test_warp_refinement_on_exact_renders(solver):
    """Ray-cast reference at a perturbed pose, query at the truth: the warp recovers it."""
    from gsplatloc.synthetic import make_room, render_view, trajectory

    room = make_room(0)
    cam = Camera(320, 240, 262.5, 262.5, 160.0, 120.0)
    R, t = trajectory(room, 8, "query", seed=0)[2]
    q, _ = render_view(room, R, t, cam)
    if solver == "gn":
        dR, dC = rotation_from_axis_angle(np.radians([1.5, -1.0, 0.8])), np.array([0.03, -0.02, 0.02])
    else:  # the paper's Adam (lr 1e-3, 250 steps) is a local refiner: smaller start error
        dR, dC = rotation_from_axis_angle(np.radians([0.3, -0.2, 0.2])), np.array([0.01, -0.01, 0.005])
    R0 = dR @ R
    t0 = -R0 @ (camera_center(R, t) + dC)
    ref, depth = render_view(room, R0, t0, cam)
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    res = refine(T(q) / 255, T(ref) / 255, T(depth), torch.ones(240, 320), T(cam.K), T(R0), T(t0),
                 WarpConfig(solver=solver))
    e0 = pose_error(R0, t0, R, t)
    e1 = pose_error(res.R.double().numpy(), res.t.double().numpy(), R, t)
    if solver == "gn":
        assert e1[0] < 0.002 and e1[1] < 0.05, (e0, e1)  # 2 mm, 0.05 deg from 4 cm / 2 deg
    else:
        assert e1[0] < 0.3 * e0[0], (e0, e1)
    assert res.loss <= res.initial_loss


def test_warp_reprojection_term():
    """Fine's 2D-3D matches as an extra term: exact matches keep the warp at the truth with
    the photometric loss unchanged; matches consistent with a pose 5 cm off pull the warp
    there and raise the photometric loss far past the localizer's tolerance (its gate)."""
    from gsplatloc.synthetic import make_room, render_view, trajectory

    room = make_room(0)
    cam = Camera(320, 240, 262.5, 262.5, 160.0, 120.0)
    R, t = trajectory(room, 8, "query", seed=0)[2]
    q, qdepth = render_view(room, R, t, cam)
    R0 = rotation_from_axis_angle(np.radians([1.0, -0.5, 0.5])) @ R
    t0 = -R0 @ (camera_center(R, t) + np.array([0.02, -0.01, 0.01]))
    ref, depth = render_view(room, R0, t0, cam)
    rng = np.random.default_rng(0)
    v, u = np.nonzero(qdepth > 0)
    pick = rng.choice(len(u), 300, replace=False)
    uv = np.stack([u[pick], v[pick]], -1) + 0.5
    z = qdepth[v[pick], u[pick]]
    Xc = np.stack([(uv[:, 0] - cam.cx) / cam.fx * z, (uv[:, 1] - cam.cy) / cam.fy * z, z], -1)
    Xw = (Xc - t) @ R  # world points seen at uv by the true camera
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    args = (T(q) / 255, T(ref) / 255, T(depth), torch.ones(240, 320), T(cam.K), T(R0), T(t0), WarpConfig())
    plain = refine(*args)
    good = refine(*args, geo=(Xw, uv))
    e = pose_error(good.R.double().numpy(), good.t.double().numpy(), R, t)
    assert e[0] < 0.002 and e[1] < 0.05, e
    assert good.photometric <= 1.1 * plain.photometric + 1e-6
    # the same points seen by a camera 5 cm to the side
    C_bad = camera_center(R, t) + np.array([0.05, 0.0, 0.0])
    t_bad = -R @ C_bad
    Xb = Xw @ R.T + t_bad
    uv_bad = np.stack([cam.fx * Xb[:, 0] / Xb[:, 2] + cam.cx, cam.fy * Xb[:, 1] / Xb[:, 2] + cam.cy], -1)
    bad = refine(*args, geo=(Xw, uv_bad))
    e_bad = pose_error(bad.R.double().numpy(), bad.t.double().numpy(), R, t)
    assert e_bad[0] > 0.01, e_bad  # pulled toward the wrong pose ...
    assert bad.photometric > 1.25 * plain.photometric, (bad.photometric, plain.photometric)  # ... exposed


def test_cli_localize_and_evaluate(room_map, room_scene, tmp_path, capsys):
    from gsplatloc.cli import main

    _, map_dir = room_map
    poses = tmp_path / "poses.txt"
    assert main(["localize", str(map_dir), str(room_scene.root), "--variant", "coarse", "--out", str(poses),
                 "--device", "cpu"]) == 0
    lines = poses.read_text().splitlines()
    assert len(lines) == len(room_scene.queries)
    name, *vals = lines[0].split()
    assert name in {f.name for f in room_scene.queries} and len(vals) == 7
    q = np.array(vals[:4], float)
    assert abs(np.linalg.norm(q) - 1) < 1e-6
    # a loose image with --intrinsics; and a noise image reported in the unlocalized file
    import cv2

    f = room_scene.queries[1]
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(0).integers(0, 256, (192, 256, 3), dtype=np.uint8))
    intr = ",".join(str(v) for v in (f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy))
    out2 = tmp_path / "p2.txt"
    assert main(["localize", str(map_dir), str(f.image_path), str(noise), "--intrinsics", intr,
                 "--variant", "base", "--out", str(out2), "--device", "cpu"]) == 0
    assert len(out2.read_text().splitlines()) == 1
    failed = (tmp_path / "p2.unlocalized.txt").read_text()
    assert "noise.png" in failed
    # evaluate writes the contract JSON
    rep = tmp_path / "r.json"
    assert main(["evaluate", str(map_dir), str(room_scene.root), "--variant", "coarse", "--out", str(rep),
                 "--device", "cpu"]) == 0
    data = json.loads(rep.read_text())
    assert data["variants"]["coarse"]["num_queries"] == len(room_scene.queries)
    assert "median cm" in capsys.readouterr().out


def test_cli_bad_inputs(room_map, tmp_path, capsys):
    from gsplatloc.cli import main

    _, map_dir = room_map
    assert main(["evaluate", str(tmp_path / "nomap"), str(tmp_path), "--device", "cpu"]) == 2
    assert "error:" in capsys.readouterr().err
    img = tmp_path / "x.png"
    img.write_bytes(b"not an image")
    assert main(["localize", str(map_dir), str(img), "--intrinsics", "1,1,1,1", "--out", str(tmp_path / "p.txt"),
                 "--device", "cpu"]) == 1
    assert "unreadable" in (tmp_path / "p.unlocalized.txt").read_text()
    import cv2

    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((64, 64, 3), np.uint8))
    assert main(["localize", str(map_dir), str(good), "--out", str(tmp_path / "p.txt"), "--device", "cpu"]) == 1
    assert "intrinsics unknown" in (tmp_path / "p.unlocalized.txt").read_text()


def test_query_with_other_intrinsics(room_localizer, room_scene):
    """A query from a different camera (cropped and zoomed: other focal, principal point and
    size) localizes with its own K."""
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
    base = room_localizer.localize(img, f.camera.K, variant="base")
    other = room_localizer.localize(zoom, K, variant="base")
    assert other.localized
    e_other = pose_error(other.R, other.t, f.R, f.t)
    e_base = pose_error(base.R, base.t, f.R, f.t)
    assert e_other[0] < max(0.05, 3 * e_base[0]) and e_other[1] < 2.0, (e_base, e_other)
