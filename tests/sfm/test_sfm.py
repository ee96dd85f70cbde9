"""Structure from motion (pycolmap), the ``images`` scene format and video frames.

Fixtures are rendered in the test with the project's room generator (a photo-textured
corner seen from 12 poses on an arc, 320x240), so the true poses are known; nothing here
reads ../shared. SfM runs with 2048 SIFT features per image to stay fast.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from gsplatloc import cli
from gsplatloc.errors import SceneError
from gsplatloc.geometry import look_at
from gsplatloc.data import detect_format, load_scene
from gsplatloc.data.scene import Camera
from gsplatloc.sfm.align import aligned_pose_errors, similarity_align
from gsplatloc.sfm.pairs import choose_matcher, is_numbered_sequence, sequential_pairs
from gsplatloc.sfm.pipeline import run_sfm
from gsplatloc.synthetic import TEXTURES, make_room, render_view
from gsplatloc.synthetic.textures import skimage_data_dir
from gsplatloc.sfm.video import extract_frames, sharpness
from helpers import one_line_error

FEATURES = 2048
NUM_VIEWS = 12


def corner_views(n: int = NUM_VIEWS, w: int = 320, h: int = 240, seed: int = 0):
    """Room, camera and n world-to-camera poses on an arc 2.3-2.7 m from a textured corner."""
    room = make_room(seed)
    cam = Camera(w, h, 0.82 * w, 0.82 * w, w / 2, h / 2)
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(n):
        a = i / (n - 1)
        ang = math.radians(20 + 50 * a)
        r = 2.5 + 0.2 * math.sin(3 * a)
        c = np.array([r * math.cos(ang), r * math.sin(ang), 1.35 + 0.15 * math.sin(5 * a)])
        poses.append(look_at(c, np.array([0.3, 0.3, 0.9]) + rng.uniform(-0.15, 0.15, 3)))
    return room, cam, poses


def write_png(path: Path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def skimage_photo(key: str, w: int = 320, h: int = 240) -> np.ndarray:
    img = cv2.imread(str(skimage_data_dir() / TEXTURES[key][0]), cv2.IMREAD_COLOR)
    return cv2.cvtColor(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)




@pytest.fixture(scope="module")
def corner(tmp_path_factory):
    """12 rendered views + 1 unrelated photo in ``photos/``, and their true poses."""
    root = tmp_path_factory.mktemp("corner")
    photos = root / "photos"
    photos.mkdir()
    room, cam, poses = corner_views()
    truth = {}
    for i, (R, t) in enumerate(poses):
        rgb, _ = render_view(room, R, t, cam)
        write_png(photos / f"view_{i:02d}.png", rgb)
        truth[f"view_{i:02d}.png"] = (R, t)
    write_png(photos / "zz_other.png", skimage_photo("hubble"))  # does not belong to the scene
    return root, photos, truth, cam


@pytest.fixture(scope="module")
def corner_sfm(corner):
    """One SfM run with every 4th registered image as a query (work folder kept)."""
    root, photos, truth, cam = corner
    out, work = root / "scene", root / "work"
    report = run_sfm(photos, out, query_every=4, max_features=FEATURES, work_dir=work, keep_work=True)
    return report, out, work


# --------------------------------------------------------------------------- SfM


def test_sfm_recovers_the_poses(corner, corner_sfm):
    root, photos, truth, cam = corner
    report, out, _ = corner_sfm
    assert report.num_images == NUM_VIEWS + 1
    assert report.num_registered == NUM_VIEWS
    assert report.unregistered == ["zz_other.png"]
    assert report.matcher == "exhaustive"
    assert report.mean_reprojection_error < 1.0
    assert report.num_points > 200
    scene = load_scene(out)
    assert scene.format == "colmap" and scene.units == "sfm"
    assert {f.name for f in scene.frames} == set(truth)
    est = {f.name: (f.R, f.t) for f in scene.frames}
    err = aligned_pose_errors(est, truth)
    assert err["median_center_error_pct"] < 1.0, err
    assert err["max_center_error"] < 0.03 * err["scene_size"], err
    assert err["max_rotation_deg"] < 1.0, err
    # undistorted PINHOLE cameras close to the true intrinsics, images written at their size
    for f in scene.frames:
        assert (f.camera.width, f.camera.height) == (cam.width, cam.height)
        assert f.distortion is None
        assert abs(f.camera.fx / cam.fx - 1) < 0.02 and abs(f.camera.cx - cam.cx) < 2
    img = scene.frames[0].load_image()
    assert img.shape == (cam.height, cam.width, 3)
    # the report lives in scene.json, unregistered images included
    meta = json.loads((out / "scene.json").read_text())
    assert meta["sfm"]["unregistered"] == ["zz_other.png"]
    assert meta["sfm"]["num_registered"] == NUM_VIEWS and meta["sfm"]["time_s"] > 0
    assert "re-triangulated" in meta["sfm"]["points3D"]


def test_query_split_points_from_mapping_images_only(corner_sfm):
    report, out, work = corner_sfm
    names = sorted(f"view_{i:02d}.png" for i in range(NUM_VIEWS))
    assert report.queries == names[::4]
    assert (out / "test.txt").read_text().split() == names[::4]
    scene = load_scene(out)
    assert sorted(f.name for f in scene.queries) == names[::4]
    assert len(scene.mapping) == NUM_VIEWS - 3
    # the model the points came from: no track element of a query image
    tri = pycolmap.Reconstruction(str(work / "triangulated"))
    full = pycolmap.Reconstruction(str(work / "model"))
    qids = {im.image_id for im in full.images.values() if im.name in set(report.queries)}
    assert len(qids) == 3
    assert tri.num_points3D() == len(scene.points) == report.num_points
    for p in tri.points3D.values():
        ids = [el.image_id for el in p.track.elements]
        assert not qids & set(ids)
        assert len(set(ids)) >= 2
    # the SfM model itself did use the query images (so the split changed something)
    assert any(el.image_id in qids for p in full.points3D.values() for el in p.track.elements)
    # every scene point is in front of (and projects into) at least two mapping cameras
    P = scene.points
    seen = np.zeros(len(P), int)
    for f in scene.mapping:
        x = P @ f.R.T + f.t
        u = f.camera.fx * x[:, 0] / x[:, 2] + f.camera.cx
        v = f.camera.fy * x[:, 1] / x[:, 2] + f.camera.cy
        seen += (x[:, 2] > 0) & (u >= 0) & (u < f.camera.width) & (v >= 0) & (v < f.camera.height)
    assert np.mean(seen >= 2) > 0.98


def test_images_format_detect_cache_and_queries(corner, capsys):
    root, photos_src, truth, _ = corner
    photos = root / "my photos"
    shutil.copytree(photos_src, photos)
    (photos / "zz_other.png").unlink()
    before = sorted(p.name for p in photos.iterdir())
    assert detect_format(photos) == "images"
    (photos / "test.txt").write_text("view_03.png\nview_07.png\n")
    assert detect_format(photos) == "images"  # test.txt is allowed
    scene = load_scene(photos, query_every=None, progress=False)
    assert scene.format == "images"
    assert sorted(f.name for f in scene.queries) == ["view_03.png", "view_07.png"]
    cache = root / ".my photos.gsplatloc-sfm"
    assert (cache / "scene" / "sparse" / "0").is_dir() and (cache / "work" / "model").is_dir()
    assert sorted(p.name for p in photos.iterdir()) == sorted(before + ["test.txt"])  # nothing written inside
    # same request: the cached scene is read as it is
    capsys.readouterr()
    again = load_scene(photos)
    assert "reusing" in capsys.readouterr().out
    assert [f.name for f in again.queries] == [f.name for f in scene.queries]
    # another query split: the SfM model is reused, only the split and points are redone
    split = load_scene(photos, query_every=3, progress=False)
    names = sorted(truth)
    assert sorted(f.name for f in split.queries) == names[::3]
    meta = json.loads((cache / "scene" / "scene.json").read_text())
    assert meta["sfm"]["reused"] is True
    assert np.allclose(again.mapping[0].R, {f.name: f for f in split.frames}[again.mapping[0].name].R)
    # no query option: the cached split is kept (evaluate after build-map --query-every)
    (photos / "test.txt").unlink()
    capsys.readouterr()
    kept = load_scene(photos)
    assert "reusing" in capsys.readouterr().out
    assert sorted(f.name for f in kept.queries) == names[::3]
    # another image list invalidates the cache
    (photos / "view_11.png").unlink()
    capsys.readouterr()
    fewer = load_scene(photos)
    assert "reusing" not in capsys.readouterr().out
    assert len(fewer.frames) == NUM_VIEWS - 1 and not fewer.queries


def test_too_few_and_unrelated_images(tmp_path):
    two = tmp_path / "two"
    two.mkdir()
    write_png(two / "a.png", skimage_photo("astronaut"))
    write_png(two / "b.png", skimage_photo("coffee"))
    assert detect_format(two) == "images"
    with pytest.raises(SceneError) as e:
        run_sfm(two, tmp_path / "out2", progress=False)
    one_line_error(e, "2 image(s)", "at least 3")
    with pytest.raises(SceneError) as e:
        load_scene(two, progress=False)
    one_line_error(e, "at least 3")
    # three unrelated photos: SIFT features, but no model of 3 images
    three = tmp_path / "three"
    shutil.copytree(two, three)
    write_png(three / "c.png", skimage_photo("chelsea"))
    with pytest.raises(SceneError) as e:
        run_sfm(three, tmp_path / "out3", max_features=FEATURES, progress=False)
    msg = one_line_error(e, str(three))
    assert "do not match" in msg or "no model" in msg or "only" in msg, msg
    assert not (tmp_path / "out3").exists() and not (tmp_path / ".out3.sfm-work").exists()
    # an empty folder and a folder with other files are not photo folders
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneError) as e:
        run_sfm(tmp_path / "empty", tmp_path / "o", progress=False)
    one_line_error(e, "0 image(s)")
    (three / "notes.md").write_text("x")
    with pytest.raises(SceneError) as e:
        load_scene(three)
    one_line_error(e, "unknown scene format")


# --------------------------------------------------------------------------- matcher choice, alignment


def test_matcher_rule_and_pairs():
    seq = [f"frame_{i:06d}.jpg" for i in range(0, 600, 10)]
    assert is_numbered_sequence(seq)
    assert is_numbered_sequence([f"{i:04d}.jpg" for i in (1, 2, 3, 4, 6, 7, 8, 9, 10, 12)])
    assert not is_numbered_sequence(["cat.jpg", "dog.jpg", "house.jpg"])
    assert not is_numbered_sequence([f"IMG_{i}.jpg" for i in (1, 5, 900, 901, 4000)])
    assert choose_matcher(seq)[0] == "sequential"
    assert choose_matcher(seq[:20])[0] == "exhaustive"  # small sets: always exhaustive
    assert choose_matcher([f"{chr(97 + i % 26)}{chr(97 + i // 26)}_photo.jpg" for i in range(60)])[0] == "exhaustive"
    assert choose_matcher(["a.jpg", "b.jpg", "c.jpg"] * 20, from_video=True)[0] == "sequential"
    assert choose_matcher(seq, "exhaustive") == ("exhaustive", "requested")
    with pytest.raises(SceneError):
        choose_matcher(seq, "vocab")
    names = [f"f{i}.jpg" for i in range(100)]  # natural order: f2 before f10
    pairs = sequential_pairs(names, overlap=5, quadratic=True, loop_keyframes=10)
    assert len(set(pairs)) == len(pairs)
    idx = {n: i for i, n in enumerate(names)}
    assert all(idx[a] < idx[b] for a, b in pairs)
    got = {(idx[a], idx[b]) for a, b in pairs}
    assert {(i, i + d) for i in range(95) for d in range(1, 6)} <= got
    assert (0, 99) in got and (0, 64) in got  # a loop pair, a quadratic pair
    assert len(got) < 100 * 99 // 2 / 4


def test_similarity_alignment():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R2, t2 = similarity_align(src, dst)
    assert abs(s - 2.5) < 1e-9 and np.allclose(R2, R) and np.allclose(t2, [1.0, -2.0, 0.5])
    # poses: a world scaled / rotated / moved gives zero error; a perturbed camera shows
    poses = {f"{i}": look_at(rng.normal(size=3) * 2, np.zeros(3)) for i in range(8)}
    moved = {}
    for k, (Ri, ti) in poses.items():
        C = -Ri.T @ ti
        Cn = 0.3 * R @ C + np.array([5.0, 0, 0])
        Rn = Ri @ R.T
        moved[k] = (Rn, -Rn @ Cn)
    e = aligned_pose_errors(moved, poses)
    assert e["max_center_error"] < 1e-9 and e["max_rotation_deg"] < 1e-6 and abs(e["scale"] - 1 / 0.3) < 1e-9


# --------------------------------------------------------------------------- video


def _write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()


def test_extract_frames_skips_blurred(tmp_path):
    base = skimage_photo("astronaut", 480, 360)
    frames, blurred = [], {7, 15, 22}
    for i in range(30):
        f = np.roll(base, 3 * i, axis=1)[20:260, 20:340]
        if i in blurred:
            f = cv2.GaussianBlur(f, (0, 0), 3.0)
        frames.append(np.ascontiguousarray(f))
    video = tmp_path / "walk.mp4"
    _write_video(video, frames, 10.0)
    assert sharpness(frames[7]) < 0.3 * sharpness(frames[6])
    # one slot per frame: the blurred frames are skipped, the others kept
    kept = extract_frames(video, tmp_path / "f10", fps=10.0)
    idx = [int(p.stem.split("_")[1]) for p in kept]
    assert idx == [i for i in range(30) if i not in blurred]
    assert all(p.is_file() and p.suffix == ".jpg" for p in kept)
    skipped = (tmp_path / "f10" / "skipped_frames.txt").read_text().split("\n")[1:]
    assert sorted(int(ln.split()[0]) for ln in skipped if ln) == sorted(blurred)
    img = cv2.imread(str(kept[0]))
    assert img.shape == (240, 320, 3)
    # two frames per slot: the sharp one of each pair is taken, no slot is lost
    kept = extract_frames(video, tmp_path / "f5", fps=5.0)
    idx = [int(p.stem.split("_")[1]) for p in kept]
    assert len(idx) == 15 and not set(idx) & blurred
    assert [i // 2 for i in idx] == list(range(15))
    # no threshold: every slot
    assert len(extract_frames(video, tmp_path / "all", fps=10.0, blur_threshold=0.0)) == 30
    with pytest.raises(SceneError) as e:
        extract_frames(tmp_path / "f5" / "skipped_frames.txt", tmp_path / "x")
    one_line_error(e, "cannot open the video")


def test_sfm_from_video_cli(corner, tmp_path):
    root, photos, truth, cam = corner
    names = sorted(truth)
    frames = [cv2.cvtColor(cv2.imread(str(photos / n)), cv2.COLOR_BGR2RGB) for n in names]
    video = tmp_path / "corner.mp4"
    # each view held for 3 frames at 6 fps, the middle one blurred: 2 fps gives one view per slot
    seq = []
    for f in frames:
        seq += [f, cv2.GaussianBlur(f, (0, 0), 2.5), f]
    _write_video(video, seq, 6.0)
    out = tmp_path / "scene"
    assert cli.main(["sfm", str(video), "--out", str(out), "--fps", "2", "--matcher", "sequential",
                     "--query-every", "5"]) == 0
    scene = load_scene(out)
    assert len(scene.frames) == NUM_VIEWS and len(scene.queries) == 3
    meta = json.loads((out / "scene.json").read_text())
    assert meta["sfm"]["matcher"] == "sequential" and meta["sfm"]["frames_from_video"] == NUM_VIEWS
    # frame k of view i is frame 3i or 3i+2 (never the blurred 3i+1)
    by_view = {int(f.name.split("_")[1].split(".")[0]) // 3: f for f in scene.frames}
    assert all(int(f.name.split("_")[1].split(".")[0]) % 3 != 1 for f in scene.frames)
    est = {names[i]: (f.R, f.t) for i, f in by_view.items()}
    err = aligned_pose_errors(est, truth)
    assert err["median_center_error_pct"] < 2.0 and err["max_rotation_deg"] < 2.0, err
    assert not (tmp_path / ".scene.sfm-work").exists()  # the work folder is removed
