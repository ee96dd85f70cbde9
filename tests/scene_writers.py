"""Scene fixtures shared by the reader tests (tests/data/): known poses and intrinsics
written in each layout, and assertions that a loaded scene reproduces them.

Everything is generated in tmp_path (small noise / blob images); nothing reads ../shared.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from gsplatloc.geometry import look_at, project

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


def opengl_c2w(R, t) -> list:
    M = np.eye(4)
    M[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = -R.T @ t
    return M.tolist()
