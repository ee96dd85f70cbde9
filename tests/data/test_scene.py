"""Scene: resizing to a maximum side scales the intrinsics exactly.
"""
from __future__ import annotations


import numpy as np

from gsplatloc.geometry import project
from gsplatloc.data import load_scene
from scene_writers import world_points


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
