"""The viewer's numpy parts (no viser needed) and the CLI without viser."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from gsplatloc.errors import GsplatlocError
from gsplatloc.viewer.poses import error_color, read_poses_file, read_unlocalized, split_poses_arg, unlocalized_path
from gsplatloc.viewer.splats import covariances, feature_pca_rgb, select_splats


def test_select_splats_budget_and_opacity_floor():
    op = np.array([0.001, 0.5, 0.9, 0.2, 0.9])
    ls = np.log(np.array([[1, 1, 1], [1, 1, 1], [1, 1, 1], [3, 3, 3], [0.1, 0.1, 0.1]], float))
    assert select_splats(op, ls, None).tolist() == [1, 2, 3, 4]  # the 0.001 one never
    assert select_splats(op, ls, 2).tolist() == [2, 3]  # opacity x area: 0.9 x 1, 0.2 x 9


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
