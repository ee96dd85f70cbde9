"""7-Scenes reader: poses, splits, depth; one-line errors naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.data import detect_format, load_scene
from helpers import one_line_error
from scene_writers import assert_projects, cameras_around, plane_depth, world_points, write_png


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
