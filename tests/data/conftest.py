"""Fixtures of the scene-reader tests (tests/data/)."""
from __future__ import annotations

import numpy as np
import pytest

from scene_writers import RNG, cameras_around, world_points, write_colmap_scene


@pytest.fixture
def colmap_scene(tmp_path):
    """A canonical scene of 3 views (64x48, img_001.png the query): (root, truth {name: (R, t, K)},
    points, colours)."""
    K = np.array([[80.0, 0, 32.3], [0, 82.0, 23.9], [0, 0, 1]])
    poses = cameras_around(3)
    pts = world_points(20)
    cols = RNG.integers(0, 256, (20, 3), dtype=np.uint8)
    names = write_colmap_scene(tmp_path / "scene", poses, K, 64, 48, pts, cols)
    truth = {n: (R, t, K) for n, (R, t) in zip(names, poses)}
    return tmp_path / "scene", truth, pts, cols
