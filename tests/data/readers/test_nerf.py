"""NeRF transforms.json reader (Blender, instant-ngp): OpenGL poses, distortion,
point clouds; one-line errors naming the file.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pycolmap
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.geometry import project
from gsplatloc.data import detect_format, load_scene
from helpers import one_line_error
from scene_writers import (
    assert_blobs, assert_projects, blob_image, cameras_around, grid_points, noise_image, opengl_c2w, world_points,
    write_png,
)


# --------------------------------------------------------------------------- NeRF




def test_nerf_blender(tmp_path):
    root = tmp_path / "lego"
    w = h = 40
    angle = 0.69
    f = 0.5 * w / math.tan(0.5 * angle)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    poses = cameras_around(5, radius=4.0, height=2.0)
    truth = {}
    for split, idx in (("train", [0, 1, 2]), ("test", [3, 4])):
        frames = []
        for j, i in enumerate(idx):
            R, t = poses[i]
            rgba = noise_image(w, h, seed=i, channels=4)
            write_png(root / split / f"r_{j}.png", rgba)
            frames.append({"file_path": f"./{split}/r_{j}", "rotation": 0.01, "transform_matrix": opengl_c2w(R, t)})
            truth[f"{split}/r_{j}.png"] = (R, t, K)
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    assert detect_format(root) == "nerf"
    scene = load_scene(root)
    assert [x.name for x in scene.mapping] == ["train/r_0.png", "train/r_1.png", "train/r_2.png"]
    assert [x.name for x in scene.queries] == ["test/r_0.png", "test/r_1.png"]
    assert_projects(scene, truth, world_points(30), tol=1e-6)
    img = scene.mapping[0].load_image()  # RGBA composited onto white
    rgba = noise_image(w, h, seed=0, channels=4).astype(np.float64)
    exp = np.round(rgba[:, :, :3] * rgba[:, :, 3:] / 255 + 255 * (1 - rgba[:, :, 3:] / 255))
    assert np.abs(img.astype(np.float64) - exp).max() <= 1
    # random initial points lie where the cameras look
    assert len(scene.points) == 20_000 and scene.colors.dtype == np.uint8
    seen = np.zeros(len(scene.points), int)
    for fr in scene.mapping:
        uv, z = project(scene.points, fr.R, fr.t, fr.K)
        seen += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    assert seen.min() == 3  # inside >= 80 % as many frusta as the best-seen point: all 3
    small = load_scene(root, max_side=20)
    assert small.mapping[0].load_image().shape == (20, 20, 3)
    assert_projects(small, {n: (R, t, np.diag([0.5, 0.5, 1]) @ K) for n, (R, t, K) in truth.items()},
                    world_points(10), tol=1e-6)


@pytest.mark.parametrize("fisheye", [False, True])
def test_nerf_instant_ngp_distortion_and_ply(tmp_path, fisheye):
    from plyfile import PlyData, PlyElement

    root = tmp_path / "fox"
    w, h = 60, 80
    fl_x, fl_y, cx, cy = 70.0, 71.0, 29.3, 40.6
    k1, k2, p1, p2 = -0.12, 0.03, 0.001, -0.002
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV_FISHEYE" if fisheye else "OPENCV", 100.0, w, h)
    cam.params = [fl_x, fl_y, cx, cy, 0.05, -0.02, 0.01, -0.004] if fisheye else [fl_x, fl_y, cx, cy, k1, k2, p1, p2]
    poses = cameras_around(4)
    frames, grid = [], {}
    for i, (R, t) in enumerate(poses):
        grid[f"images/{i:04d}.jpg"] = grid_points(R, t, w, h, f=fl_x)
        write_png(root / "images" / f"{i:04d}.jpg", blob_image(w, h, cam.img_from_cam(grid[f"images/{i:04d}.jpg"] @ R.T + t)))
        frames.append({"file_path": f"images/{i:04d}.jpg", "sharpness": 30.0, "transform_matrix": opengl_c2w(R, t)})
    cloud = np.array([(0.1, 0.2, 0.3, 255, 0, 10), (-0.1, 0.0, 0.5, 1, 2, 3)],
                     dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    PlyData([PlyElement.describe(cloud, "vertex")]).write(str(root / "sparse_pc.ply"))
    meta = {"fl_x": fl_x, "fl_y": fl_y, "cx": cx, "cy": cy, "w": w, "h": h, "k1": k1, "k2": k2,
            "p1": p1, "p2": p2, "aabb_scale": 4, "ply_file_path": "sparse_pc.ply", "frames": frames}
    if fisheye:  # nerfstudio style
        meta.update(camera_model="OPENCV_FISHEYE", k1=0.05, k2=-0.02, k3=0.01, k4=-0.004, p1=0.0, p2=0.0)
    (root / "transforms.json").write_text(json.dumps(meta))
    scene = load_scene(root, test_every=2)
    assert [f.name for f in scene.queries] == ["images/0000.jpg", "images/0002.jpg"]
    for f in scene.frames:
        assert f.distortion is not None and f.distortion.fisheye == fisheye
        assert_blobs(f, grid[f.name])  # PNG bytes under a .jpg name: OpenCV decodes by content
    np.testing.assert_allclose(scene.points, [[0.1, 0.2, 0.3], [-0.1, 0.0, 0.5]], atol=1e-6)
    np.testing.assert_array_equal(scene.colors, [[255, 0, 10], [1, 2, 3]])
    # undistorted, pinhole: per-frame intrinsics override, no distortion keys -> exact projection
    for fr in meta["frames"]:
        fr["fl_x"] = 50.0
    for k in ("k1", "k2", "k3", "k4", "p1", "p2", "camera_model", "ply_file_path"):
        meta.pop(k, None)
    (root / "transforms.json").write_text(json.dumps(meta))
    scene = load_scene(root, test_every=0)
    K = np.array([[50.0, 0, cx], [0, fl_y, cy], [0, 0, 1]])
    assert_projects(scene, {f"images/{i:04d}.jpg": (R, t, K) for i, (R, t) in enumerate(poses)}, world_points(20))
    assert len(scene.points) == 20_000


def test_nerf_bad_input(tmp_path):
    root = tmp_path / "n"
    poses = cameras_around(2)
    frames = [{"file_path": f"img{i}.png", "transform_matrix": opengl_c2w(*p)} for i, p in enumerate(poses)]
    for i in range(2):
        write_png(root / f"img{i}.png", noise_image(16, 12, seed=i))
    meta = {"camera_angle_x": 0.8, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta))
    assert len(load_scene(root, test_every=0, num_random_points=10).frames) == 2
    bad = json.loads(json.dumps(meta))
    bad["frames"][1]["transform_matrix"] = (np.array(bad["frames"][1]["transform_matrix"]) * 2).tolist()
    (root / "transforms.json").write_text(json.dumps(bad))
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "transforms.json", "frames[1]", "not a rotation")
    (root / "transforms.json").write_text('{"frames": [\n{"file_path": }]}')
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "transforms.json:2", "not valid JSON")
    (root / "transforms.json").write_text(json.dumps(meta))
    (root / "img1.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "img1.png", "unreadable image")
    (root / "img1.png").unlink()
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "img1.png", "absent")


def test_nerf_ply_is_read_by_the_point_cloud_reader(tmp_path):
    """``ply_file_path`` goes through :func:`read_point_cloud`: float colours in [0, 1]
    scaled, non-finite points dropped, a corrupt file a one-line error naming it."""
    from plyfile import PlyData, PlyElement

    from gsplatloc.data.pointcloud import read_point_cloud

    root = tmp_path / "n"
    poses = cameras_around(2)
    frames = [{"file_path": f"img{i}.png", "transform_matrix": opengl_c2w(*p)} for i, p in enumerate(poses)]
    for i in range(2):
        write_png(root / f"img{i}.png", noise_image(16, 12, seed=i))
    cloud = np.array([(0.1, 0.2, 0.3, 1.0, 0.0, 0.5), (np.nan, 0.0, 0.5, 0.2, 0.2, 0.2)],
                     dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "f4"), ("green", "f4"), ("blue", "f4")])
    PlyData([PlyElement.describe(cloud, "vertex")]).write(str(root / "pc.ply"))
    (root / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": frames,
                                                      "ply_file_path": "pc.ply"}))
    scene = load_scene(root, test_every=0)
    points, colors = read_point_cloud(root / "pc.ply")
    np.testing.assert_array_equal(scene.points, points)
    np.testing.assert_array_equal(scene.colors, colors)
    np.testing.assert_allclose(scene.points, [[0.1, 0.2, 0.3]], atol=1e-6)
    np.testing.assert_array_equal(scene.colors, [[255, 0, 128]])
    (root / "pc.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nend_header\n1 2")
    with pytest.raises(SceneError) as e:
        load_scene(root, test_every=0)
    one_line_error(e, "pc.ply")
