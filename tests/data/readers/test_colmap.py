"""Scene readers: every format, written here from known poses / intrinsics, must give
R, t, K that reproduce the known projection of 3D points; distorted cameras must be
undistorted so that a point's pixel in the loaded image is its pinhole projection; bad
input must give a one-line SceneError naming the file.

Fixtures are generated in tmp_path (small noise / blob images); nothing here reads
../shared.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.geometry import look_at, project, quat_to_rotmat, rotmat_to_quat
from gsplatloc.data import detect_format, load_scene
from gsplatloc.data.depth import backproject_depth, voxel_downsample
from helpers import one_line_error

RNG = np.random.default_rng(1234)

# --------------------------------------------------------------------------- world


def cameras_around(n: int, radius: float = 3.0, height: float = 0.8, jitter: float = 0.0, seed: int = 0):
    """n world-to-camera poses on a circle looking at the origin (world z up)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n + 0.3
        c = np.array([radius * math.cos(a), radius * math.sin(a), height])
        target = rng.normal(0, jitter, 3) if jitter else np.zeros(3)
        out.append(look_at(c, target, up=(0.0, 0.0, 1.0)))
    return out


def world_points(n: int = 50, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.4, 0.4, size=(n, 3))


def noise_image(w: int, h: int, seed: int = 0, channels: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, channels), dtype=np.uint8)


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    assert cv2.imwrite(str(path), img)


def blob_image(w: int, h: int, centers, sigma: float = 1.6) -> np.ndarray:
    """Grey image with Gaussian blobs at ``centers`` (COLMAP convention: pixel centres at +0.5)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    img = np.zeros((h, w))
    for cx, cy in centers:
        img += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma * sigma))
    return np.repeat(np.clip(img * 250, 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


def blob_centroid(img: np.ndarray, near, r: int = 6) -> np.ndarray:
    """Intensity-weighted centroid (COLMAP convention) of the blob near ``near``."""
    g = img[:, :, 0].astype(np.float64)
    x0, y0 = int(near[0]), int(near[1])
    ys, xs = slice(max(0, y0 - r), y0 + r + 1), slice(max(0, x0 - r), x0 + r + 1)
    win = g[ys, xs]
    yy, xx = np.mgrid[ys, xs].astype(np.float64) + 0.5
    win = np.where(win > 0.05 * win.max(), win, 0)
    return np.array([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])


def grid_points(R, t, w, h, f=100.0, z=3.0, n=3) -> np.ndarray:
    """World points seen by (R, t) on an n x n pixel grid (well separated blobs), depth ~z."""
    us = (np.arange(n) + 0.5) / n * w
    vs = (np.arange(n) + 0.5) / n * h
    uv = np.array([(u, v) for v in vs for u in us])
    xc = np.concatenate([(uv - [w / 2, h / 2]) / f * z, np.full((len(uv), 1), z)], axis=1)
    return (xc - t) @ R  # R^T (x - t)


def assert_blobs(frame, pts, tol=0.08, margin=6, r=6):
    """The loaded (undistorted) image has a blob at the pinhole projection of each point."""
    img = frame.load_image()
    w, h = frame.camera.width, frame.camera.height
    uv, z = project(pts, frame.R, frame.t, frame.K)
    n = 0
    for p, zz in zip(uv, z):
        if zz > 0 and margin <= p[0] <= w - margin and margin <= p[1] <= h - margin:
            np.testing.assert_allclose(blob_centroid(img, p, r=r), p, atol=tol)
            n += 1
    assert n >= 4, n


def assert_projects(scene, truth: dict, points: np.ndarray, tol: float = 1e-6, key=lambda n: n):
    """Every frame's R, t, K reproduce the true projection of ``points``."""
    seen = 0
    for f in scene.frames:
        R, t, K = truth[key(f.name)]
        uv_true, z_true = project(points, R, t, K)
        uv, z = project(points, f.R, f.t, f.K)
        ok = z_true > 0.1
        assert ok.any()
        np.testing.assert_allclose(uv[ok], uv_true[ok], atol=tol, rtol=0)
        np.testing.assert_allclose(z, z_true, atol=1e-6)
        seen += 1
    assert seen == len(truth)




def plane_depth(R, t, K, w, h, n=np.array([0.0, 0.0, 1.0]), d=-0.5) -> np.ndarray:
    """Depth (camera z) of the world plane n.X = d seen by (R, t, K), pixel centres at +0.5."""
    C = -R.T @ t
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
    wr = rays @ R  # R^T r per pixel
    s = (d - n @ C) / (wr @ n)
    return np.where(s > 0, s, 0.0)


# --------------------------------------------------------------------------- COLMAP fixture


def write_colmap_scene(root: Path, poses, K, w, h, points, colors, binary=False, sub="sparse/0",
                       model="PINHOLE", params=None, test=("img_001.png",), images=None, depths=None,
                       with_points=True):
    root.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    if params is None:
        params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    cam = pycolmap.Camera.create_from_model_name(1, model, 100.0, w, h)
    cam.params = list(params)
    rec.add_camera_with_trivial_rig(cam)
    names = []
    for i, (R, t) in enumerate(poses, start=1):
        name = f"img_{i - 1:03d}.png"
        names.append(name)
        im = pycolmap.Image(name=name, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.asarray(t, float)))
        img = images[name] if images is not None else noise_image(w, h, seed=i)
        write_png(root / "images" / name, img)
        if depths is not None:
            mm = np.clip(np.round(depths[name] * 1000), 0, 65535).astype(np.uint16)
            write_png(root / "depths" / (Path(name).stem + ".png"), mm)
    if with_points:
        for p, c in zip(points, colors):
            rec.add_point3D(np.asarray(p, float), pycolmap.Track(), np.asarray(c, np.uint8))
    mdir = root / sub
    mdir.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(mdir))
    if test is not None:
        (root / "test.txt").write_text("".join(n + "\n" for n in test))
    (root / "scene.json").write_text(json.dumps({"name": "fixture", "units": "metres"}))
    return names


@pytest.fixture
def colmap_scene(tmp_path):
    K = np.array([[80.0, 0, 32.3], [0, 82.0, 23.9], [0, 0, 1]])
    poses = cameras_around(3)
    pts = world_points(20)
    cols = RNG.integers(0, 256, (20, 3), dtype=np.uint8)
    names = write_colmap_scene(tmp_path / "scene", poses, K, 64, 48, pts, cols)
    truth = {n: (R, t, K) for n, (R, t) in zip(names, poses)}
    return tmp_path / "scene", truth, pts, cols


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


# --------------------------------------------------------------------------- depth.py


def test_backproject_depth_round_trip(colmap_scene, tmp_path):
    K = np.array([[50.0, 0, 30.0], [0, 52.0, 20.5], [0, 0, 1]])
    w, h = 60, 40
    poses = cameras_around(4, radius=2.5, height=1.5)
    depths, images = {}, {}
    for i, (R, t) in enumerate(poses):
        name = f"img_{i:03d}.png"
        depths[name] = plane_depth(R, t, K, w, h, n=np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0]), d=-0.3)
        images[name] = noise_image(w, h, seed=i)
    write_colmap_scene(tmp_path / "d", poses, K, w, h, [], [], images=images, depths=depths, test=None,
                       with_points=False)
    frames = load_scene(tmp_path / "d").mapping
    # stride 1, a voxel smaller than a pixel footprint: every pixel is a point; exact colours
    pts, cols = backproject_depth(frames[:1], stride=1, voxel=1e-5)
    assert len(pts) == w * h and cols.dtype == np.uint8
    f = frames[0]
    uv, z = project(pts, f.R, f.t, f.K)
    px = np.floor(uv).astype(int)
    np.testing.assert_allclose(uv - px, 0.5, atol=1e-3)  # back at the pixel centres
    img = f.load_image()
    np.testing.assert_array_equal(cols, img[px[:, 1], px[:, 0]])
    np.testing.assert_allclose(z, f.load_depth()[px[:, 1], px[:, 0]], atol=1e-5)
    # bounded point count, max_depth filter
    pts, cols = backproject_depth(frames, max_points=500)
    assert 0 < len(pts) <= 500
    n = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])
    np.testing.assert_allclose(pts @ n, -0.3, atol=2e-3)
    near, _ = backproject_depth(frames[:1], stride=1, voxel=1e-5, max_depth=float(np.median(f.load_depth())))
    assert 0 < len(near) < w * h
    empty, ec = backproject_depth([])
    assert empty.shape == (0, 3) and ec.shape == (0, 3)


def test_voxel_downsample_means():
    xyz = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [1.5, 1.5, 1.5]])
    rgb = np.array([[0, 0, 0], [100, 200, 50], [7, 7, 7]], np.uint8)
    p, c = voxel_downsample(xyz, rgb, voxel=1.0)
    order = np.argsort(p[:, 0])
    np.testing.assert_allclose(p[order], [[0.015, 0.02, 0.025], [1.5, 1.5, 1.5]])
    np.testing.assert_array_equal(c[order], [[50, 100, 25], [7, 7, 7]])
    p, _ = voxel_downsample(RNG.uniform(0, 1, (5000, 3)), np.zeros((5000, 3), np.uint8), voxel=1e-3, max_points=100)
    assert len(p) <= 100


# --------------------------------------------------------------------------- 7-Scenes


def write_7scenes(root: Path, seqs=(1, 2), nframes=2, train=(1,), test=(2,), ext="png", depth=True):
    from gsplatloc.data.readers.sevenscenes import DEPTH_FOCAL

    Kd = np.array([[DEPTH_FOCAL, 0, 320.0], [0, DEPTH_FOCAL, 240.0], [0, 0, 1]])
    truth = {}
    poses = cameras_around(len(seqs) * nframes, radius=2.0, height=1.2, jitter=0.05)
    k = 0
    for s in seqs:
        d = root / f"seq-{s:02d}"
        d.mkdir(parents=True)
        for i in range(nframes):
            R, t = poses[k]
            k += 1
            stem = f"frame-{i:06d}"
            c2w = np.eye(4)
            c2w[:3, :3] = R.T
            c2w[:3, 3] = -R.T @ t
            np.savetxt(d / f"{stem}.pose.txt", c2w, fmt="%.10e", delimiter="\t")
            img = np.zeros((480, 640, 3), np.uint8)
            img[:, :, 0] = 30 * s + i
            write_png(d / f"{stem}.color.{ext}", img)
            if depth:
                z = plane_depth(R, t, Kd, 640, 480, d=-0.3)
                mm = np.clip(np.round(z * 1000), 0, 65535).astype(np.uint16)
                mm[:40, :40] = 65535  # invalid
                write_png(d / f"{stem}.depth.png", mm)
            truth[f"seq-{s:02d}/{stem}.color.{ext}"] = (R, t)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{s}\n" for s in train))
    (root / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in test))
    return truth


def test_7scenes(tmp_path):
    root = tmp_path / "stairs"
    truth = write_7scenes(root)
    assert detect_format(root) == "7scenes"
    assert detect_format(tmp_path) == "7scenes"  # a folder holding one scene
    scene = load_scene(tmp_path)
    assert scene.root == root and scene.format == "7scenes" and scene.units == "metres"
    assert [f.name for f in scene.mapping] == ["seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png"]
    assert [f.name for f in scene.queries] == ["seq-02/frame-000000.color.png", "seq-02/frame-000001.color.png"]
    K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
    assert_projects(scene, {n: (R, t, K) for n, (R, t) in truth.items()}, world_points(30), tol=1e-5)
    # depth: 585-focal sensor resampled into the 525 RGB camera; back-projection lies on the plane
    f = scene.mapping[0]
    d = f.load_depth()
    assert d.shape == (480, 640) and d[:44, :44].max() == 0  # 65535 invalid (and outside the depth FOV)
    assert (d[:, :25] == 0).all() and (d[240, 40:600] > 0).all()  # depth covers 525/585 of the width
    assert len(scene.points) > 1000
    np.testing.assert_allclose(scene.points[:, 2], -0.3, atol=0.01)
    # a given focal overrides; unregistered depth used as is
    shifted = load_scene(root, depth_principal_point=(330.0, 242.0)).frames[0]
    np.testing.assert_allclose(np.array(shifted.depth_calibration.K).reshape(3, 3)[:2, 2], [330.0, 242.0])
    s2 = load_scene(root, focal=500.0, register_depth=False)
    assert s2.frames[0].camera.fx == 500.0 and s2.frames[0].depth_calibration is None
    assert (s2.frames[0].load_depth()[:, :25] > 0).any()


def test_7scenes_jpg_and_bad_input(tmp_path):
    root = tmp_path / "s"
    write_7scenes(root, ext="jpg", depth=False)
    scene = load_scene(root, format="7scenes")
    assert scene.frames[0].name.endswith(".color.jpg") and len(scene.points) == 0
    pose = root / "seq-01" / "frame-000001.pose.txt"
    good = pose.read_text()
    pose.write_text("\n".join(["2 0 0 0", "0 2 0 0", "0 0 2 0", "0 0 0 1"]))
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, str(pose), "not a rotation")
    pose.write_text("1 0 0\n0 1 0")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, str(pose), "malformed")
    pose.write_text(good)
    (root / "TestSplit.txt").write_text("sequence2\nseq two\n")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "TestSplit.txt:2", "malformed")
    (root / "TestSplit.txt").write_text("sequence2\n")
    (root / "seq-02" / "frame-000000.color.jpg").unlink()
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "frame-000000.color", "absent")


# --------------------------------------------------------------------------- Cambridge


def write_cambridge(root: Path, w=64, h=48, focal=70.0, radial=0.0, nvm_scale=1.0, ntrain=3, ntest=2,
                    images=None, pts=None):
    root.mkdir(parents=True, exist_ok=True)
    poses = cameras_around(ntrain + ntest, jitter=0.05)
    names = [f"seq1/frame{i + 1:05d}.png" for i in range(ntrain)] + [f"seq2/frame{i + 1:05d}.png" for i in range(ntest)]
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    lines = {"train": [], "test": []}
    for i, (n, (R, t)) in enumerate(zip(names, poses)):
        C = -R.T @ t
        q = rotmat_to_quat(R)
        lines["train" if i < ntrain else "test"].append(f"{n} " + " ".join(repr(float(v)) for v in (*C, *q)))
        write_png(root / n, images[n] if images else noise_image(w, h, seed=i))
    (root / "dataset_train.txt").write_text(header + "\n".join(lines["train"]) + "\n")
    (root / "dataset_test.txt").write_text(header + "\n".join(lines["test"]) + "\n")
    # NVM, built on images nvm_scale times larger, with .jpg names as in the dataset
    pts = world_points(12) if pts is None else pts
    cam_lines = []
    for n, (R, t) in zip(names, poses):
        q = rotmat_to_quat(R)
        C = -R.T @ t
        cam_lines.append(f"{n[:-4]}.jpg {focal * nvm_scale!r} " + " ".join(repr(float(v)) for v in (*q, *C)) + f" {radial!r} 0")
    pt_lines = []
    for j, X in enumerate(pts):
        meas = []
        for ci, (R, t) in enumerate(poses):
            xc = R @ X + t
            xu = xc[:2] / xc[2]
            # distorted normalised point x_d with x_u = x_d (1 + k |x_d|^2) (fixed point)
            xd = xu.copy()
            for _ in range(50):
                xd = xu / (1 + radial * (xd @ xd))
            uv = xd * focal * nvm_scale
            if xc[2] <= 0 or abs(uv[0]) > w * nvm_scale / 2 or abs(uv[1]) > h * nvm_scale / 2:
                continue  # not in that image
            if j % 3 == 0 and ci >= ntrain:  # some points seen only by query images
                meas.append(f"{ci} {j} {float(uv[0])!r} {float(uv[1])!r}")
            elif j % 3 != 0:
                meas.append(f"{ci} {j} {float(uv[0])!r} {float(uv[1])!r}")
        pt_lines.append(" ".join(repr(float(v)) for v in X) + f" 10 20 {30 + j} {len(meas)} " + " ".join(meas))
    (root / "reconstruction.nvm").write_text(
        "NVM_V3\n\n" + f"{len(names)}\n" + "\n".join(cam_lines) + f"\n\n{len(pts)}\n" + "\n".join(pt_lines) + "\n\n0\n"
    )
    return {n: (R, t) for n, (R, t) in zip(names, poses)}, pts


def test_cambridge(tmp_path):
    truth, pts = write_cambridge(tmp_path / "Shop")
    assert detect_format(tmp_path / "Shop") == "cambridge"
    scene = load_scene(tmp_path / "Shop")
    assert scene.format == "cambridge" and len(scene.mapping) == 3 and len(scene.queries) == 2
    K = np.array([[70.0, 0, 32.0], [0, 70.0, 24.0], [0, 0, 1]])  # principal point: image centre
    assert_projects(scene, {n: (R, t, K) for n, (R, t) in truth.items()}, world_points(30, seed=9), tol=1e-6)
    # points measured in >= 2 mapping images only (every 3rd point is query-only)
    keep = [j for j in range(len(pts)) if j % 3 != 0]
    np.testing.assert_allclose(scene.points, pts[keep])
    np.testing.assert_array_equal(scene.colors[:, 2], [30 + j for j in keep])
    assert scene.meta["nvm_center_median_diff"] < 1e-9
    assert scene.frames[0].load_image().shape == (48, 64, 3)


def test_cambridge_nvm_scale(tmp_path):
    # NVM built on 2x larger images: the measurements overflow these images
    R0, t0 = cameras_around(5, jitter=0.05)[0]
    truth, _ = write_cambridge(tmp_path / "a", nvm_scale=2.0, pts=grid_points(R0, t0, 64, 48, f=70.0))
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "a")
    one_line_error(e, "reconstruction.nvm", "nvm_image_size")
    scene = load_scene(tmp_path / "a", nvm_image_size=(128, 96))
    K = np.array([[70.0, 0, 32.0], [0, 70.0, 24.0], [0, 0, 1]])
    assert_projects(scene, {n: (R, t, K) for n, (R, t) in truth.items()}, world_points(10), tol=1e-6)
    # the dataset's own 1920x1080 NVM with images resized to 960x540: inferred
    w, h = 960, 540
    imgs = {n: np.zeros((h, w, 3), np.uint8) for n in [f"seq1/frame{i + 1:05d}.png" for i in range(2)]
            + ["seq2/frame00001.png"]}
    R0, t0 = cameras_around(3, jitter=0.05)[0]
    pts = grid_points(R0, t0, w, h, f=600.0)
    truth, _ = write_cambridge(tmp_path / "b", w=w, h=h, focal=600.0, nvm_scale=2.0, ntrain=2, ntest=1, images=imgs, pts=pts)
    scene = load_scene(tmp_path / "b")
    assert scene.frames[0].camera.fx == pytest.approx(600.0)
    assert "1920x1080" in scene.meta["intrinsics"]


def test_cambridge_radial_undistortion(tmp_path):
    w, h, f0, k = 96, 72, 80.0, 0.08
    poses = cameras_around(5, jitter=0.05)
    names = [f"seq1/frame{i + 1:05d}.png" for i in range(3)] + [f"seq2/frame{i + 1:05d}.png" for i in range(2)]
    images, grid = {}, {}
    for n, (R, t) in zip(names, poses):
        grid[n] = grid_points(R, t, w, h, f=f0)
        centers = []
        for X in grid[n]:
            xc = R @ X + t
            xu = xc[:2] / xc[2]
            xd = xu.copy()
            for _ in range(50):  # NVM model: x_u = x_d (1 + k |x_d|^2), solved for x_d
                xd = xu / (1 + k * (xd @ xd))
            centers.append(xd * f0 + [w / 2, h / 2])
        images[n] = blob_image(w, h, centers)
    write_cambridge(tmp_path / "r", w=w, h=h, focal=f0, radial=k, images=images)
    scene = load_scene(tmp_path / "r")
    for f in scene.frames:
        assert f.distortion is not None
        assert_blobs(f, grid[f.name])
    assert load_scene(tmp_path / "r", undistort=False).frames[0].distortion is None


def test_cambridge_bad_input(tmp_path):
    root = tmp_path / "c"
    write_cambridge(root)
    text = (root / "dataset_train.txt").read_text().splitlines()
    bad = text.copy()
    bad[4] = bad[4].rsplit(" ", 4)[0] + " 2.0 0 0 0"  # quaternion of norm 2
    (root / "dataset_train.txt").write_text("\n".join(bad) + "\n")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "dataset_train.txt:5", "not a rotation")
    bad = text.copy()
    bad[3] = bad[3] + " 7"
    (root / "dataset_train.txt").write_text("\n".join(bad) + "\n")
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "dataset_train.txt:4", "malformed")
    (root / "dataset_train.txt").write_text("\n".join(text) + "\n")
    nvm = (root / "reconstruction.nvm").read_text().splitlines()
    good_nvm = list(nvm)
    j = len(nvm) - 4  # a point line: drop one token of its last measurement
    nvm[j] = nvm[j].rsplit(" ", 1)[0]
    (root / "reconstruction.nvm").write_text("\n".join(nvm))
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, f"reconstruction.nvm:{j + 1}", "malformed point line")
    nvm = good_nvm
    nvm[3] = nvm[3].split()[0] + " 70.0 1 0 0"
    (root / "reconstruction.nvm").write_text("\n".join(nvm))
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "reconstruction.nvm:4", "malformed camera line")
    (root / "reconstruction.nvm").unlink()
    with pytest.raises(SceneError) as e:
        load_scene(root)
    one_line_error(e, "reconstruction.nvm", "missing")
    assert len(load_scene(root, focal=70.0).points) == 0
    (root / "seq1" / "frame00002.png").write_bytes(b"not a png")
    with pytest.raises(SceneError) as e:
        load_scene(root, focal=70.0)
    one_line_error(e, "frame00002.png", "unreadable image")
    (root / "seq1" / "frame00002.png").unlink()
    with pytest.raises(SceneError) as e:
        load_scene(root, focal=70.0)
    one_line_error(e, "frame00002.png", "absent")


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


# --------------------------------------------------------------------------- NeRF


def opengl_c2w(R, t) -> list:
    M = np.eye(4)
    M[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = -R.T @ t
    return M.tolist()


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


# --------------------------------------------------------------------------- shared behaviour


def test_colmap_bad_input(colmap_scene, tmp_path):
    root, truth, _, _ = colmap_scene
    imgs = root / "sparse" / "0" / "images.txt"
    good = imgs.read_text()
    lines = good.splitlines()
    i = next(k for k, l in enumerate(lines) if l and not l.startswith("#"))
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


def test_missing_folder_and_unknown_format(tmp_path):
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "nowhere")
    one_line_error(e, "nowhere", "no such scene folder")
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "nowhere", format="tum")
    one_line_error(e, "nowhere", "no such scene folder")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hello")
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "empty")
    one_line_error(e, "empty", "unknown scene format")
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "empty", format="bogus")
    one_line_error(e, "bogus")
    for fmt, what in (("colmap", "COLMAP model"), ("7scenes", "7-Scenes"), ("cambridge", "dataset_train"),
                      ("tum", "rgb.txt"), ("nerf", "transforms")):
        with pytest.raises(SceneError) as e:
            load_scene(tmp_path / "empty", format=fmt)
        one_line_error(e, what)


def test_format_forcing_and_detection(tmp_path, colmap_scene):
    root, truth, _, _ = colmap_scene
    # a folder that is both a canonical scene and a NeRF scene: detection order picks COLMAP
    frames = [{"file_path": f"images/{n}", "transform_matrix": opengl_c2w(R, t)} for n, (R, t, K) in truth.items()]
    K = next(iter(truth.values()))[2]
    (root / "transforms.json").write_text(json.dumps({"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2],
                                                      "cy": K[1, 2], "frames": frames}))
    assert detect_format(root) == "colmap"
    as_nerf = load_scene(root, format="nerf", test_every=0, num_random_points=100)
    assert as_nerf.format == "nerf"
    assert_projects(as_nerf, truth, world_points(10), key=lambda n: n.split("/", 1)[1])
    assert_projects(load_scene(root), truth, world_points(10))


def test_max_side_scales_intrinsics(colmap_scene):
    root, truth, _, _ = colmap_scene
    scene = load_scene(root, max_side=32)
    s = 0.5
    for f in scene.frames:
        assert (f.camera.width, f.camera.height) == (32, 24)
        assert f.load_image().shape == (24, 32, 3)
        R, t, K = truth[f.name]
        np.testing.assert_allclose(f.K, np.diag([s, s, 1]) @ K)
    pts = world_points(10)
    full = load_scene(root)
    for a, b in zip(scene.frames, full.frames):
        np.testing.assert_allclose(project(pts, a.R, a.t, a.K)[0], project(pts, b.R, b.t, b.K)[0] * s, atol=1e-9)
    assert load_scene(root, max_side=1000).frames[0].camera == full.frames[0].camera


def test_same_world_through_every_reader(tmp_path):
    """One world, one camera (640x480, f 525, centre (320, 240)), written in all five
    layouts: every reader gives the same pixel for the same 3D point."""
    poses = cameras_around(3, radius=2.5, height=0.5, jitter=0.05)
    K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
    X = np.array([[0.1, -0.2, 0.15], [-0.3, 0.25, -0.1]])
    expected = [project(X, R, t, K)[0] for R, t in poses]
    blank = np.zeros((480, 640, 3), np.uint8)
    got = {}
    # canonical COLMAP
    write_colmap_scene(tmp_path / "colmap", poses, K, 640, 480, X, np.zeros((2, 3), np.uint8), test=None,
                       images={f"img_{i:03d}.png": blank for i in range(3)})
    got["colmap"] = load_scene(tmp_path / "colmap").frames
    # 7-Scenes (its standard RGB intrinsics are this camera)
    for i, (R, t) in enumerate(poses):
        d = tmp_path / "7s" / f"seq-{i + 1:02d}"
        d.mkdir(parents=True)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
        np.savetxt(d / "frame-000000.pose.txt", c2w)
        write_png(d / "frame-000000.color.png", blank)
    (tmp_path / "7s" / "TrainSplit.txt").write_text("sequence1\nsequence2\nsequence3\n")
    got["7scenes"] = load_scene(tmp_path / "7s").frames
    # Cambridge (focal from the NVM, principal point at the image centre)
    names = [f"seq1/frame{i + 1:05d}.png" for i in range(3)]
    rows = [f"{n} " + " ".join(repr(float(v)) for v in (*(-R.T @ t), *rotmat_to_quat(R))) for n, (R, t) in zip(names, poses)]
    (tmp_path / "cam").mkdir()
    (tmp_path / "cam" / "dataset_train.txt").write_text("h\nh\n\n" + "\n".join(rows) + "\n")
    cams = [f"{n} 525.0 " + " ".join(repr(float(v)) for v in (*rotmat_to_quat(R), *(-R.T @ t))) + " 0 0"
            for n, (R, t) in zip(names, poses)]
    (tmp_path / "cam" / "reconstruction.nvm").write_text("NVM_V3\n\n3\n" + "\n".join(cams) + "\n\n0\n")
    for n in names:
        write_png(tmp_path / "cam" / n, blank)
    got["cambridge"] = load_scene(tmp_path / "cam").frames
    # TUM (TUM's integer-centre 319.5, 239.5 = the ROS default camera)
    tum = tmp_path / "tum"
    lines, gt = [], []
    for i, (R, t) in enumerate(poses):
        write_png(tum / "rgb" / f"{i}.png", blank)
        lines.append(f"{10 + i}.0 rgb/{i}.png")
        q = rotmat_to_quat(R.T)  # camera-to-world
        C = -R.T @ t
        gt.append(f"{10 + i}.0 " + " ".join(repr(float(v)) for v in (*C, q[1], q[2], q[3], q[0])))
    (tum / "rgb.txt").write_text("\n".join(lines) + "\n")
    (tum / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    got["tum"] = load_scene(tum, camera="ros", test_every=0).frames
    # NeRF (instant-ngp keys)
    frames = []
    for i, (R, t) in enumerate(poses):
        write_png(tmp_path / "nerf" / f"{i}.png", blank)
        frames.append({"file_path": f"{i}.png", "transform_matrix": opengl_c2w(R, t)})
    (tmp_path / "nerf" / "transforms.json").write_text(json.dumps(
        {"fl_x": 525.0, "fl_y": 525.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480, "frames": frames}))
    got["nerf"] = load_scene(tmp_path / "nerf", test_every=0, num_random_points=10).frames
    for fmt, frs in got.items():
        assert len(frs) == 3, fmt
        for f, exp in zip(sorted(frs, key=lambda f: f.name), expected):
            np.testing.assert_allclose(project(X, f.R, f.t, f.K)[0], exp, atol=1e-6, err_msg=fmt)
