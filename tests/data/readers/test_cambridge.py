"""Cambridge Landmarks reader: dataset_*.txt poses, NVM focal and scale, radial
undistortion; one-line errors naming the file and line.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.geometry import rotmat_to_quat
from gsplatloc.data import detect_format, load_scene
from helpers import one_line_error
from scene_writers import (
    assert_blobs, assert_projects, blob_image, cameras_around, grid_points, noise_image, world_points, write_png,
)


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
