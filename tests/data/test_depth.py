"""data/depth.py: depth maps back-projected to coloured points, voxel downsampling.
"""
from __future__ import annotations


import numpy as np

from gsplatloc.geometry import project
from gsplatloc.data import load_scene
from gsplatloc.data.depth import backproject_depth, voxel_downsample
from scene_writers import RNG, cameras_around, noise_image, plane_depth, write_colmap_scene


# --------------------------------------------------------------------------- depth.py


def test_backproject_depth_round_trip(tmp_path):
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
