"""The viewer's numpy parts (no viser needed) and the CLI without viser."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from gsplatloc.errors import GsplatlocError
from gsplatloc.viewer.poses import error_color, read_poses_file, read_unlocalized, split_poses_arg, unlocalized_path
from gsplatloc.viewer.camera import frame_view, look_distance, overview, scene_frame
from gsplatloc.viewer.splats import covariances, cut_mask, feature_pca_rgb, select_splats, size_mask


def test_select_splats_budget_and_opacity_floor():
    op = np.array([0.001, 0.5, 0.9, 0.2, 0.9])
    ls = np.log(np.array([[1, 1, 1], [1, 1, 1], [1, 1, 1], [3, 3, 3], [0.1, 0.1, 0.1]], float))
    assert select_splats(op, ls, None).tolist() == [1, 2, 3, 4]  # the 0.001 one never
    assert select_splats(op, ls, 2).tolist() == [2, 3]  # opacity x area: 0.9 x 1, 0.2 x 9


def test_size_and_cut_masks():
    s = np.arange(1, 101, dtype=float)
    assert size_mask(s, 100.0).all() and size_mask(s, 98.0).sum() == 98
    assert cut_mask(s, 1.0).all() and not cut_mask(s, 0.5)[-1] and cut_mask(s, 0.5)[0]


def test_first_view_of_a_frame():
    """An OpenCV world-to-camera pose (x right, y down, z forward) as viser's view."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [100, 10, -30], degrees=True).as_matrix()
    C = np.array([1.0, 2.0, 0.5])
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    frame = SimpleNamespace(R=R, t=-R @ C, K=K, camera=SimpleNamespace(width=640, height=480), center=C)
    pts = C + np.array([[0, 0, 2.0], [0.1, 0, 3.0], [0, 0, -5.0]]) @ R  # depths 2 and 3 in front, one behind
    v = frame_view(frame, pts, fallback_distance=9.0)
    np.testing.assert_allclose(v.position, C)
    np.testing.assert_allclose(v.look_at, C + 2.5 * R[2])  # the median depth in front, along z
    np.testing.assert_allclose(v.up, -R[1])
    assert np.isclose(v.fov, 2 * np.arctan(240 / 500))
    assert look_distance(R, -R @ C, pts[2:], 9.0) == 9.0  # nothing in front
    sf = scene_frame(np.random.default_rng(0).normal(size=(100, 3)), [frame])
    np.testing.assert_allclose(sf.up, -R[1])
    o = overview(sf)
    assert np.allclose(o.look_at, sf.center) and (o.position - sf.center) @ sf.up > 0  # from above


def test_covariances_match_rotation_and_scales():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    ls = np.log(rng.uniform(0.01, 0.5, size=(5, 3)))
    cov = covariances(q * 3.0, ls)  # unnormalised quaternions are normalised
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    ref = R @ (np.exp(2 * ls)[:, :, None] * np.eye(3)) @ R.transpose(0, 2, 1)
    np.testing.assert_allclose(cov, ref, rtol=1e-5, atol=1e-8)


def test_feature_pca_rgb_separates_clusters():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=64), rng.normal(size=64)
    f = np.concatenate([a + 0.05 * rng.normal(size=(100, 64)), b + 0.05 * rng.normal(size=(100, 64))])
    rgb = feature_pca_rgb(f)
    assert rgb.shape == (200, 3) and rgb.min() >= 0 and rgb.max() <= 1
    assert np.linalg.norm(rgb[:100].mean(0) - rgb[100:].mean(0)) > 0.5  # two descriptors, two colours


def test_poses_files(tmp_path):
    p = tmp_path / "POSES.txt"
    p.write_text("# comment\nq1.png 1 0 0 0 1 2 3\n")
    (R, t), = read_poses_file(p).values()
    np.testing.assert_allclose(R, np.eye(3))
    np.testing.assert_allclose(t, [1, 2, 3])
    unlocalized_path(p).write_text("# queries that were NOT localized: name reason\nq2.png too few PnP inliers\n")
    assert read_unlocalized(unlocalized_path(p)) == {"q2.png": "too few PnP inliers"}
    p.write_text("q1.png 2 0 0 0 1 2 3\n")
    with pytest.raises(GsplatlocError, match="POSES.txt:1"):
        read_poses_file(p)
    assert split_poses_arg("base=out/P.txt") == ("base", Path("out/P.txt"))
    assert split_poses_arg(str(p)) == (None, p)


def test_error_colors_go_green_to_red():
    g, y, r = error_color(0.5, 0.1), error_color(3.0, 0.5), error_color(20.0, 0.1)
    assert g[1] > g[0] and r[0] > r[1] and y[0] > g[0] and y[1] > r[1]
    assert error_color(0.5, 10.0) == r  # a large rotation alone is red
    assert error_color(float("nan"), float("nan")) == (128, 128, 128)


def test_view_without_viser_names_the_extra(monkeypatch, capsys, tmp_path):
    from gsplatloc.cli.parser import main

    monkeypatch.setitem(sys.modules, "viser", None)  # `import viser` raises ImportError
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "pip install 'gsplatloc[viewer]'" in err
