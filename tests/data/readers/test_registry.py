"""Format detection and forcing, missing folders, and one world written in every
layout giving the same pixels through every reader.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.geometry import project, rotmat_to_quat
from gsplatloc.data import detect_format, load_scene
from helpers import one_line_error
from scene_writers import assert_projects, cameras_around, opengl_c2w, world_points, write_colmap_scene, write_png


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
