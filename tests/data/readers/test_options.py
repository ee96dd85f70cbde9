"""Reader options: a typo'd or foreign option is a one-line error naming it and the
reader's accepted options; the common query options pass every reader; string options
with fixed choices are checked at the entry."""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.data import load_scene
from gsplatloc.geometry import rotmat_to_quat
from gsplatloc.data.readers.registry import COMMON_OPTIONS, FORMATS, _module, reader_options
from helpers import one_line_error
from scene_writers import cameras_around, opengl_c2w, world_points, write_colmap_scene, write_png


def test_typo_option_fails_with_the_accepted_ones(colmap_scene):
    root = colmap_scene[0]
    with pytest.raises(SceneError) as e:
        load_scene(root, test_evrey=2)
    msg = one_line_error(e, "'test_evrey'", "colmap reader", "accepted:", "test_every", "undistort")
    assert "test_list" in msg
    with pytest.raises(SceneError) as e:
        load_scene(root, format="colmap", nvm_image_size=(64, 48))  # a cambridge option
    one_line_error(e, "'nvm_image_size'", "colmap")


def test_common_options_pass_every_reader(colmap_scene):
    root = colmap_scene[0]
    assert set(COMMON_OPTIONS) == {"test_every", "query_every"}
    # build-map --query-every passes both spellings whatever the format: the colmap reader
    # takes test_every and ignores query_every
    scene = load_scene(root, query_every=2, test_every=2)
    assert len(scene.frames) == 3


def _write(fmt: str, root, poses) -> None:
    """Six views of one camera (640x480, f 525), blank, in ``fmt``'s layout with no split
    file: the split comes from the options alone."""
    K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
    blank = np.zeros((480, 640, 3), np.uint8)
    if fmt == "colmap":
        write_colmap_scene(root, poses, K, 640, 480, world_points(4), np.zeros((4, 3), np.uint8), test=None,
                           images={f"img_{i:03d}.png": blank for i in range(len(poses))})
    elif fmt == "7scenes":
        for i, (R, t) in enumerate(poses):
            c2w = np.eye(4)
            c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
            (root / "seq-01").mkdir(parents=True, exist_ok=True)
            np.savetxt(root / "seq-01" / f"frame-{i:06d}.pose.txt", c2w)
            write_png(root / "seq-01" / f"frame-{i:06d}.color.png", blank)
    elif fmt == "cambridge":
        names = [f"seq1/frame{i + 1:05d}.png" for i in range(len(poses))]
        rows = [f"{n} " + " ".join(repr(float(v)) for v in (*(-R.T @ t), *rotmat_to_quat(R)))
                for n, (R, t) in zip(names, poses)]
        cams = [f"{n} 525.0 " + " ".join(repr(float(v)) for v in (*rotmat_to_quat(R), *(-R.T @ t))) + " 0 0"
                for n, (R, t) in zip(names, poses)]
        for n in names:
            write_png(root / n, blank)
        (root / "dataset_train.txt").write_text("h\nh\n\n" + "\n".join(rows) + "\n")
        (root / "reconstruction.nvm").write_text(f"NVM_V3\n\n{len(cams)}\n" + "\n".join(cams) + "\n\n0\n")
    elif fmt == "tum":
        lines, gt = [], []
        for i, (R, t) in enumerate(poses):
            write_png(root / "rgb" / f"{i}.png", blank)
            lines.append(f"{10 + i}.0 rgb/{i}.png")
            q, C = rotmat_to_quat(R.T), -R.T @ t  # camera-to-world
            gt.append(f"{10 + i}.0 " + " ".join(repr(float(v)) for v in (*C, q[1], q[2], q[3], q[0])))
        (root / "rgb.txt").write_text("\n".join(lines) + "\n")
        (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    elif fmt == "nerf":
        frames = []
        for i, (R, t) in enumerate(poses):
            write_png(root / f"{i}.png", blank)
            frames.append({"file_path": f"{i}.png", "transform_matrix": opengl_c2w(R, t)})
        (root / "transforms.json").write_text(json.dumps(
            {"fl_x": 525.0, "fl_y": 525.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480, "frames": frames}))


#: readers whose query split the common options set (test_every), and those without a split option
SPLIT_BY_TEST_EVERY = ("colmap", "7scenes", "tum", "nerf")
NO_SPLIT_OPTION = ("cambridge",)


@pytest.mark.parametrize("fmt", SPLIT_BY_TEST_EVERY + NO_SPLIT_OPTION)
def test_common_options_reach_the_reader_that_takes_them(tmp_path, fmt):
    """Both spellings pass every file-based reader: one declaring test_every splits every
    3rd of its six frames off as queries (query_every, 2, is not its option); one without
    a split option reads the scene it reads without them. (The images reader, which runs
    SfM, takes query_every: tests/sfm/test_sfm.py.)"""
    assert set(SPLIT_BY_TEST_EVERY + NO_SPLIT_OPTION) | {"images"} == set(FORMATS)
    takes = "test_every" in reader_options(fmt)
    assert takes == (fmt in SPLIT_BY_TEST_EVERY) and "query_every" not in reader_options(fmt), fmt
    _write(fmt, tmp_path / fmt, cameras_around(6, radius=2.5, height=0.5, jitter=0.05))
    plain = load_scene(tmp_path / fmt, format=fmt)
    scene = load_scene(tmp_path / fmt, format=fmt, query_every=2, test_every=3)
    assert len(scene.frames) == len(plain.frames) == 6, fmt
    if takes:
        assert len(scene.queries) == 2 and len(plain.queries) != 2, (fmt, len(scene.queries), len(plain.queries))
    else:
        assert [f.name for f in scene.queries] == [f.name for f in plain.queries], fmt


def test_no_reader_swallows_options():
    for fmt in FORMATS:
        params = inspect.signature(_module(fmt).read).parameters.values()
        assert not any(p.kind is p.VAR_KEYWORD for p in params), fmt
        assert reader_options(fmt), fmt


def test_unknown_option_of_the_images_reader_runs_no_sfm(tmp_path):
    photos = tmp_path / "photos"
    write_png(photos / "a.png", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SceneError) as e:
        load_scene(photos, matchr="sequential")
    one_line_error(e, "'matchr'", "images reader", "matcher")
    assert not (tmp_path / ".photos.gsplatloc-sfm").exists()


def test_fixed_choices_are_checked(colmap_scene):
    root = colmap_scene[0]
    with pytest.raises(SceneError) as e:
        load_scene(root, undistort="crp")
    one_line_error(e, "undistort", "'crp'", "crop, keep")
