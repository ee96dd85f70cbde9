"""COLMAP reader (canonical scene): text and binary models, test lists, distorted
cameras undistorted at load, depth back-projection, one-line errors on bad input.
"""
from __future__ import annotations


import cv2
import numpy as np
import pycolmap
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.data import detect_format, load_scene
from helpers import one_line_error
from scene_writers import (
    RNG, assert_blobs, assert_projects, blob_image, cameras_around, grid_points, plane_depth, world_points,
    write_colmap_scene,
)


# --------------------------------------------------------------------------- COLMAP tests


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_text_and_binary(tmp_path, binary):
    K = np.array([[80.0, 0, 32.3], [0, 82.0, 23.9], [0, 0, 1]])
    poses = cameras_around(4, jitter=0.1)
    pts = world_points(30)
    cols = RNG.integers(0, 256, (30, 3), dtype=np.uint8)
    names = write_colmap_scene(tmp_path / "s", poses, K, 64, 48, pts, cols, binary=binary)
    assert detect_format(tmp_path / "s") == "colmap"
    scene = load_scene(tmp_path / "s")
    assert scene.format == "colmap" and scene.name == "fixture" and scene.units == "metres"
    assert [f.name for f in scene.queries] == ["img_001.png"]
    assert sorted(f.name for f in scene.mapping) == ["img_000.png", "img_002.png", "img_003.png"]
    assert_projects(scene, {n: (R, t, K) for n, (R, t) in zip(names, poses)}, world_points(40, seed=5))
    np.testing.assert_allclose(np.sort(scene.points, axis=0), np.sort(pts, axis=0), atol=1e-12)
    order = np.lexsort(pts.T)
    np.testing.assert_array_equal(scene.colors[np.lexsort(scene.points.T)], cols[order])
    img = scene.mapping[0].load_image()
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert scene.mapping[0].depth_path is None


def test_colmap_sparse_dir_without_test_list(tmp_path):
    K = np.array([[60.0, 0, 20.0], [0, 60.0, 15.0], [0, 0, 1]])
    poses = cameras_around(4)
    names = write_colmap_scene(tmp_path / "s", poses, K, 40, 30, world_points(5), np.zeros((5, 3), np.uint8),
                               sub="sparse", test=None)
    scene = load_scene(tmp_path / "s")
    assert len(scene.mapping) == 4 and scene.queries == []
    assert_projects(scene, {n: (R, t, K) for n, (R, t) in zip(names, poses)}, world_points(10, seed=3))
    scene = load_scene(tmp_path / "s", test_every=2)
    assert [f.name for f in scene.queries] == ["img_000.png", "img_002.png"]


@pytest.mark.parametrize("model,params", [
    ("OPENCV", [120.0, 118.0, 40.7, 30.2, -0.18, 0.04, 0.002, -0.001]),
    ("SIMPLE_RADIAL", [120.0, 40.7, 30.2, 0.12]),
    ("OPENCV_FISHEYE", [110.0, 111.0, 40.2, 29.8, 0.05, -0.02, 0.01, -0.004]),
])
def test_colmap_distorted_camera_is_undistorted(tmp_path, model, params):
    w, h = 80, 60
    poses = cameras_around(2)
    cam = pycolmap.Camera.create_from_model_name(1, model, 100.0, w, h)
    cam.params = params
    images, grid = {}, {}
    for i, (R, t) in enumerate(poses):
        name = f"img_{i:03d}.png"
        grid[name] = grid_points(R, t, w, h, f=params[0])
        images[name] = blob_image(w, h, cam.img_from_cam(grid[name] @ R.T + t))  # pycolmap's distortion
    write_colmap_scene(tmp_path / "s", poses, None, w, h, world_points(3), np.zeros((3, 3), np.uint8), model=model,
                       params=params, images=images)
    scene = load_scene(tmp_path / "s")
    for f in scene.frames:
        assert f.distortion is not None and f.distortion.fisheye == ("FISHEYE" in model)
        assert f.load_image().shape == (h, w, 3)
        assert_blobs(f, grid[f.name])  # at the pinhole projection with the new K
    # max_side keeps the undistortion and scales K exactly
    small = scene.with_max_side(40).frames[0]
    assert small.load_image().shape == (30, 40, 3)
    np.testing.assert_allclose(small.K[:2], scene.frames[0].K[:2] * 0.5)


def test_colmap_keep_mode_keeps_focal(tmp_path):
    params = [120.0, 118.0, 40.7, 30.2, -0.18, 0.04, 0.002, -0.001]
    write_colmap_scene(tmp_path / "s", cameras_around(2), None, 80, 60, world_points(3), np.zeros((3, 3), np.uint8),
                       model="OPENCV", params=params)
    f = load_scene(tmp_path / "s", undistort="keep").frames[0]
    assert (f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy) == (120.0, 118.0, 40.7, 30.2)
    crop = load_scene(tmp_path / "s").frames[0]
    white = np.full((60, 80, 3), 255, np.uint8)
    from gsplatloc.data.scene import undistort

    assert undistort(white, crop.distortion, crop.native, cv2.INTER_LINEAR).min() > 250  # no black border


def test_colmap_depth_backprojection_when_no_points(tmp_path):
    K = np.array([[70.0, 0, 32.0], [0, 70.0, 24.0], [0, 0, 1]])
    w, h = 64, 48
    poses = cameras_around(3, radius=2.0, height=1.0)
    depths, images = {}, {}
    for i, (R, t) in enumerate(poses):
        name = f"img_{i:03d}.png"
        depths[name] = plane_depth(R, t, K, w, h)
        images[name] = np.full((h, w, 3), (40 + 50 * i, 100, 200), np.uint8)
    write_colmap_scene(tmp_path / "s", poses, K, w, h, [], [], images=images, depths=depths, test=None,
                       with_points=False)
    scene = load_scene(tmp_path / "s")
    assert scene.has_depth and scene.meta["points_source"] == "depth back-projection"
    assert len(scene.points) > 100
    np.testing.assert_allclose(scene.points[:, 2], -0.5, atol=2e-3)  # on the plane z = -0.5 (mm rounding)
    assert set(map(tuple, scene.colors[:, 1:])) == {(100, 200)}
    d = scene.mapping[0].load_depth()
    np.testing.assert_allclose(d, np.round(depths["img_000.png"] * 1000) / 1000, atol=1e-6)



def test_colmap_bad_input(colmap_scene, tmp_path):
    root, truth, _, _ = colmap_scene
    imgs = root / "sparse" / "0" / "images.txt"
    good = imgs.read_text()
    lines = good.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln and not ln.startswith("#"))
    tok = lines[i].split()
    tok[1:5] = ["2.0", "0", "0", "0"]
    lines[i] = " ".join(tok)
    imgs.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, f"images.txt:{i + 1}", "not a rotation")
    tok[1:5] = ["1.0", "0", "zero", "0"]
    lines[i] = " ".join(tok)
    imgs.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, f"images.txt:{i + 1}", "malformed")
    imgs.write_text(good)
    (root / "test.txt").write_text("img_001.png\nnope.png\n")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "test.txt:2", "nope.png")
    (root / "test.txt").write_text("img_001.png\n")
    (root / "images" / "img_002.png").write_bytes(b"garbage")
    scene = load_scene(root)  # images decode lazily
    with pytest.raises(SceneError) as e:
        next(f for f in scene.frames if f.name == "img_002.png").load_image()
    one_line_error(e, "img_002.png", "unreadable image")
    (root / "images" / "img_002.png").unlink()
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "img_002.png", "absent")
    # binary model with a truncated file
    write_colmap_scene(tmp_path / "b", cameras_around(2), truth["img_000.png"][2], 64, 48, world_points(3),
                       np.zeros((3, 3), np.uint8), binary=True)
    data = (tmp_path / "b" / "sparse" / "0" / "images.bin").read_bytes()
    (tmp_path / "b" / "sparse" / "0" / "images.bin").write_bytes(data[:40])
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "b")
    one_line_error(e, "sparse/0", "unreadable COLMAP model")
