"""TUM RGB-D reader: timestamp association, interpolated ground truth, fr1/fr2
distortion; one-line errors naming the file and line.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.geometry import quat_to_rotmat
from gsplatloc.data import detect_format, load_scene
from helpers import one_line_error
from scene_writers import assert_blobs, assert_projects, blob_image, grid_points, plane_depth, world_points, write_png


# --------------------------------------------------------------------------- TUM RGB-D


def tum_pose(t: float):
    """Smooth c2w trajectory: linear position, constant-axis rotation (slerp is exact)."""
    C = np.array([0.5 * t - 2.0, 0.2 * t, 1.0])
    ang = 0.3 * t
    axis = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])
    q_c2w = np.array([math.cos(ang / 2), *(math.sin(ang / 2) * axis)])
    return C, q_c2w


def write_tum(root: Path, n=9, gt_rate=100.0, depth_lag=0.01, skip_gt_after=None, distorted_images=None,
              fr="fr3"):
    root.mkdir(parents=True, exist_ok=True)
    t0 = 1000.0
    stamps = [t0 + 0.1337 * i + 0.0031 for i in range(n)]
    rgb, dep, truth = ["# color images", "# timestamp filename"], ["# depth maps"], {}
    from gsplatloc.data.readers.tum import CAMERAS

    (fx, fy, cx, cy), _ = CAMERAS[fr]
    K = np.array([[fx, 0, cx + 0.5], [0, fy, cy + 0.5], [0, 0, 1]])
    for i, ts in enumerate(stamps):
        name = f"rgb/{ts:.6f}.png"
        rgb.append(f"{ts:.6f} {name}")
        C, q = tum_pose(ts - t0)
        Rc = quat_to_rotmat(q)
        R = Rc.T
        truth[name] = (R, -R @ C, K)
        img = distorted_images[i] if distorted_images is not None else np.full((480, 640, 3), i, np.uint8)
        write_png(root / name, img)
        if i != 1:  # frame 1 has no depth
            dname = f"depth/{ts + depth_lag:.6f}.png"
            dep.append(f"{ts + depth_lag:.6f} {dname}")
            z = plane_depth(R, -R @ C, K, 640, 480, n=np.array([0.0, 0.0, 1.0]), d=3.5)
            write_png(root / dname, np.clip(np.round(z * 5000), 0, 65535).astype(np.uint16))
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    ts = t0
    while ts < stamps[-1] + 0.05:
        if skip_gt_after is None or not (skip_gt_after < ts < skip_gt_after + 0.2):
            C, q = tum_pose(ts - t0)
            gt.append(f"{ts:.4f} " + " ".join(repr(float(v)) for v in (*C, q[1], q[2], q[3], q[0])))
        ts += 1.0 / gt_rate
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return truth, stamps


def test_tum(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg3_fixture"
    truth, stamps = write_tum(root)
    assert detect_format(root) == "tum"
    scene = load_scene(root)
    assert scene.format == "tum" and scene.meta["intrinsics"] == "fr3"
    cam = scene.frames[0].camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (535.4, 539.2, 320.6, 248.1)  # +0.5 pixel convention
    # GT at 100 Hz, rgb between samples: interpolated poses are exact for this trajectory
    front = np.array([-1.7, 0.1, 3.0]) + world_points(30)  # the cameras look along world +z
    assert_projects(scene, truth, front, tol=1e-4)
    # split: every 4th from index 2
    order = sorted(truth)
    assert [f.name for f in scene.queries] == [order[2], order[6]]
    assert len(scene.mapping) == 7
    # association: frame 1 has no depth, others do (lag 10 ms < 20 ms)
    by = {f.name: f for f in scene.frames}
    assert by[order[1]].depth_path is None and by[order[0]].depth_path is not None
    assert by[order[0]].depth_scale == 5000.0
    assert len(scene.points) > 1000
    np.testing.assert_allclose(scene.points[:, 2], 3.5, atol=2e-3)
    # nearest GT instead of interpolation: within 5 ms of motion
    near = load_scene(root, interpolate=False)
    assert max(np.linalg.norm(a.center - b.center) for a, b in zip(near.frames, scene.frames)) < 0.01
    # test.txt wins over the rule
    (root / "test.txt").write_text(Path(order[3]).name + "\n")
    assert [f.name for f in load_scene(root).queries] == [order[3]]


def test_tum_association_rules(tmp_path):
    root = tmp_path / "fr3_lag"
    truth, stamps = write_tum(root, depth_lag=0.03, skip_gt_after=1000.0 + 0.1337 * 4)
    scene = load_scene(root, format="tum", test_every=0)
    names = sorted(truth)
    # depth 30 ms late: no depth association at 20 ms, but with depth_offset it works
    assert all(f.depth_path is None for f in scene.frames)
    assert len(scene.points) == 0
    # GT gap around frame 5: dropped (no sample within 20 ms)
    assert names[5] not in {f.name for f in scene.frames} and scene.meta["dropped_no_gt"] == 1
    scene = load_scene(root, depth_offset=-0.03, test_every=0)
    assert sum(f.depth_path is not None for f in scene.frames) == len(scene.frames) - 1
    scene = load_scene(root, max_difference=0.05, test_every=0)
    assert sum(f.depth_path is not None for f in scene.frames) == len(scene.frames) - 1


def test_tum_fr1_distortion_and_override(tmp_path):
    from gsplatloc.data.readers.tum import CAMERAS

    (fx, fy, cx, cy), d = CAMERAS["fr1"]
    cam = pycolmap.Camera.create_from_model_name(1, "FULL_OPENCV", 100.0, 640, 480)
    cam.params = [fx, fy, cx + 0.5, cy + 0.5, d[0], d[1], d[2], d[3], d[4], 0, 0, 0]
    imgs, grid = [], []
    for i in range(3):
        C, q = tum_pose(0.1337 * i + 0.0031)
        R = quat_to_rotmat(q).T
        t = -R @ C
        grid.append(grid_points(R, t, 640, 480, f=fx, n=5))
        imgs.append(blob_image(640, 480, cam.img_from_cam(grid[-1] @ R.T + t), sigma=2.0))
    root = tmp_path / "rgbd_dataset_freiburg1_desk"
    write_tum(root, n=3, distorted_images=imgs, fr="fr1")
    scene = load_scene(root, test_every=0)
    assert scene.meta["intrinsics"] == "fr1"
    for f, g in zip(sorted(scene.frames, key=lambda f: f.name), grid):
        assert f.distortion is not None
        assert_blobs(f, g, tol=0.1, margin=10, r=8)
    assert load_scene(root, camera="fr3").frames[0].distortion is None
    over = load_scene(root, intrinsics=(500, 501, 319.5, 239.5)).frames[0]
    assert (over.camera.fx, over.camera.cx) == (500.0, 320.0) and over.distortion is None


def test_tum_bad_input(tmp_path):
    root = tmp_path / "fr3_bad"
    write_tum(root, n=3)
    gt = (root / "groundtruth.txt").read_text().splitlines()
    bad = gt.copy()
    bad[5] = "1000.03 1 2 3 0 0 0 0"
    (root / "groundtruth.txt").write_text("\n".join(bad))
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "groundtruth.txt:6", "not a rotation")
    bad[5] = "1000.03 1 2 3"
    (root / "groundtruth.txt").write_text("\n".join(bad))
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "groundtruth.txt:6", "malformed")
    (root / "groundtruth.txt").write_text("\n".join(gt))
    rgb = (root / "rgb.txt").read_text().splitlines()
    first = rgb[2].split()[1]
    (root / first).unlink()
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, first, "absent", "rgb.txt")
    with pytest.raises(SceneError) as e:
        load_scene(root, camera="fr9")
    one_line_error(e, "fr9")
