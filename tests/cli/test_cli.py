"""The command line (gsplatloc.cli): every exit status it has -- 0 done, 1 nothing localized,
2 bad input (one ``error:`` line, or argparse's usage error), 130 Ctrl-C -- and output files
that say what the Python API says (the poses file re-parsed against the API's R and t)."""
import json

import cv2
import numpy as np
import pytest

from gsplatloc import __version__
from gsplatloc.cli import main
from gsplatloc.geometry import quat_to_rotmat
from gsplatloc.localize import Localizer
from gsplatloc.mapping import GaussianMap
from gsplatloc.mapping.trainer import Trainer


def read_poses(path) -> dict:
    """{name: (R, t)} of a poses file: ``name qw qx qy qz tx ty tz`` (world-to-camera)."""
    poses = {}
    for line in path.read_text().splitlines():
        name, *vals = line.split()
        assert len(vals) == 7, line
        q, t = np.array(vals[:4], float), np.array(vals[4:], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-6 and q[0] >= 0, line
        poses[name] = (quat_to_rotmat(q), t)
    return poses


def _intrinsics(K) -> str:
    return ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


# --------------------------------------------------------------------------- 0: success


def test_version_and_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == __version__
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "build-map" in capsys.readouterr().out


def test_localize_writes_the_api_poses(room_map, room_scene, tmp_path, capsys):
    """Every line of POSES.txt, parsed back, is the pose Localizer.localize returns for the
    same query (so a conjugated quaternion or a camera-to-world pose cannot pass)."""
    _, map_dir = room_map
    poses = tmp_path / "poses.txt"
    assert main(["localize", str(map_dir), str(room_scene.root), "--variant", "coarse", "--out", str(poses),
                 "--device", "cpu"]) == 0
    got = read_poses(poses)
    unlocalized = tmp_path / "poses.unlocalized.txt"
    listed = {ln.split()[0] for ln in unlocalized.read_text().splitlines()[1:]} if unlocalized.exists() else set()
    # the API on the map as the command reads it: the same queries localized, the same poses
    loc = Localizer(GaussianMap.load(map_dir), device="cpu")
    api = {f.name: loc.localize(f.load_image(), f.camera.K, variant="coarse", name=f.name) for f in room_scene.queries}
    assert set(got) == {n for n, r in api.items() if r.localized} and len(got) >= len(api) // 2
    assert listed == {n for n, r in api.items() if not r.localized}
    for name, (R, t) in got.items():
        np.testing.assert_allclose(R, api[name].R, atol=1e-6, err_msg=name)  # float32 R via a 10-digit quaternion
        np.testing.assert_allclose(t, api[name].t, atol=1e-6, err_msg=name)
    assert f"{len(got)}/{len(room_scene.queries)} localized" in capsys.readouterr().out


def test_localize_images_with_intrinsics(room_map, room_scene, tmp_path):
    """Loose image files with --intrinsics: the localized one in POSES.txt (as the API has
    it), the noise image listed in POSES.unlocalized.txt with its reason, exit 0."""
    _, map_dir = room_map
    f = room_scene.queries[1]
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(0).integers(0, 256, (192, 256, 3), dtype=np.uint8))
    out = tmp_path / "p2.txt"
    assert main(["localize", str(map_dir), str(f.image_path), str(noise), "--intrinsics", _intrinsics(f.camera.K),
                 "--variant", "base", "--out", str(out), "--device", "cpu"]) == 0
    got = read_poses(out)
    assert list(got) == [f.image_path.name]
    res = Localizer(GaussianMap.load(map_dir), device="cpu").localize(f.load_image(), f.camera.K, variant="base")
    np.testing.assert_allclose(got[f.image_path.name][0], res.R, atol=1e-6)
    np.testing.assert_allclose(got[f.image_path.name][1], res.t, atol=1e-8)
    failed = (tmp_path / "p2.unlocalized.txt").read_text().splitlines()
    assert failed[0].startswith("#") and len(failed) == 2 and failed[1].startswith("noise.png ")


def test_evaluate_writes_the_report(room_map, room_scene, tmp_path, capsys):
    _, map_dir = room_map
    rep = tmp_path / "r.json"
    assert main(["evaluate", str(map_dir), str(room_scene.root), "--variant", "coarse", "--out", str(rep),
                 "--device", "cpu"]) == 0
    data = json.loads(rep.read_text())
    assert set(data["variants"]) == {"coarse"}
    block = data["variants"]["coarse"]
    assert block["num_queries"] == len(room_scene.queries) == len(block["per_query"])
    assert "median cm" in capsys.readouterr().out


# --------------------------------------------------------------------------- 1: nothing localized


def test_nothing_localized_exits_1(room_map, tmp_path):
    _, map_dir = room_map
    img = tmp_path / "x.png"
    img.write_bytes(b"not an image")
    out = tmp_path / "p.txt"
    assert main(["localize", str(map_dir), str(img), "--intrinsics", "1,1,1,1", "--out", str(out),
                 "--device", "cpu"]) == 1
    assert out.read_text() == ""  # an empty poses file, never made-up poses
    assert "unreadable" in (tmp_path / "p.unlocalized.txt").read_text()
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((64, 64, 3), np.uint8))
    assert main(["localize", str(map_dir), str(good), "--out", str(out), "--device", "cpu"]) == 1
    assert "intrinsics unknown" in (tmp_path / "p.unlocalized.txt").read_text()


# --------------------------------------------------------------------------- 2: bad input


def _error_line(capsys, *parts: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    for p in parts:
        assert p in err, (p, err)
    return err


def test_missing_map_exits_2_naming_the_map(room_scene, tmp_path, capsys):
    """A valid scene and a missing map: the MAP is what fails, and the message names it."""
    nomap = tmp_path / "nomap"
    assert main(["evaluate", str(nomap), str(room_scene.root), "--device", "cpu"]) == 2
    _error_line(capsys, str(nomap), "map file not found")
    f = room_scene.queries[0]
    assert main(["localize", str(nomap), str(f.image_path), "--intrinsics", _intrinsics(f.camera.K),
                 "--out", str(tmp_path / "p.txt"), "--device", "cpu"]) == 2
    _error_line(capsys, str(nomap), "map file not found")
    assert not (tmp_path / "p.txt").exists()


def test_bad_scene_exits_2(room_map, tmp_path, capsys):
    _, map_dir = room_map
    assert main(["evaluate", str(map_dir), str(tmp_path / "noscene"), "--device", "cpu"]) == 2
    _error_line(capsys, "noscene", "no such scene folder")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    assert main(["build-map", str(tmp_path / "other"), "--out", str(tmp_path / "m"), "--device", "cpu"]) == 2
    _error_line(capsys, "other", "unknown scene format")


def test_sfm_errors_exit_2(tmp_path, capsys):
    from skimage import data

    (tmp_path / "two").mkdir()
    for k in ("a", "b"):
        cv2.imwrite(str(tmp_path / "two" / f"{k}.png"), data.coins())
    assert main(["sfm", str(tmp_path / "two"), "--out", str(tmp_path / "s")]) == 2
    _error_line(capsys, "at least 3")
    assert main(["sfm", str(tmp_path / "nowhere"), "--out", str(tmp_path / "s")]) == 2
    _error_line(capsys, "nowhere")
    (tmp_path / "s").mkdir()
    assert main(["sfm", str(tmp_path / "two"), "--out", str(tmp_path / "s")]) == 2
    _error_line(capsys, "already exists")


def test_no_command_exits_2_with_help(capsys):
    assert main([]) == 2
    assert "build-map" in capsys.readouterr().out


@pytest.mark.parametrize("argv, what", [
    (["localize", "M", "S", "--variant", "exact", "--out", "p.txt"], "invalid choice"),
    (["localize", "M", "S"], "--out"),
    (["build-map", "S", "--out", "M", "--iterations", "0"], "positive integer"),
    (["build-map", "S", "--out", "M", "--max-side", "big"], "positive integer"),
    (["frobnicate"], "invalid choice"),
])
def test_usage_errors_exit_2(argv, what, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "usage:" in err and what in err, err


# --------------------------------------------------------------------------- 130: Ctrl-C


def test_ctrl_c_in_build_map_exits_130_and_the_same_command_resumes(tmp_path, monkeypatch, capsys):
    from gsplatloc.synthetic import make_scene

    scene = make_scene(tmp_path / "tiny", seed=1, width=128, height=96, num_mapping=6, num_query=2)
    argv = ["build-map", str(scene), "--out", str(tmp_path / "map"), "--iterations", "6", "--max-side", "128",
            "--device", "cpu"]
    real_step = Trainer.train_step
    steps = []

    def interrupting(self):
        if self.step == 3 and not steps:
            steps.append(self.step)
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", interrupting)
    assert main(argv) == 130
    captured = capsys.readouterr()
    assert captured.err.strip().endswith("interrupted")
    assert "checkpoint saved" in captured.out + captured.err
    assert (tmp_path / "map" / "checkpoint.pt").exists() and not (tmp_path / "map" / "map.ply").exists()
    assert main(argv) == 0  # the same command resumes
    assert "resuming" in capsys.readouterr().out
    assert not (tmp_path / "map" / "checkpoint.pt").exists()
    gm = GaussianMap.load(tmp_path / "map")
    assert gm.meta["training"]["iterations"] == 6


def test_ctrl_c_in_localize_exits_130_without_a_poses_file(room_map, room_scene, tmp_path, monkeypatch, capsys):
    _, map_dir = room_map

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(Localizer, "localize", interrupted)
    out = tmp_path / "p.txt"
    assert main(["localize", str(map_dir), str(room_scene.root), "--out", str(out), "--device", "cpu"]) == 130
    assert capsys.readouterr().err.strip().endswith("interrupted")
    assert not out.exists() and not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_build_map_training_flags_reach_the_config():
    """--exposure / --no-exposure, --opaque-weight, --max-gaussians, --max-side and --render-side set
    the TrainConfig fields; without them the defaults stand."""
    from gsplatloc.cli import build_parser
    from gsplatloc.cli.commands import _train_config
    from gsplatloc.mapping import TrainConfig

    parse = lambda *a: build_parser().parse_args(["build-map", "SCENE", "--out", "MAP", "--device", "cpu", *a])  # noqa: E731
    default = _train_config(parse())
    assert default.exposure == TrainConfig().exposure
    assert _train_config(parse("--no-exposure")).exposure is False
    assert _train_config(parse("--exposure")).exposure is True
    assert default.opaque_weight == TrainConfig().opaque_weight
    assert _train_config(parse("--opaque-weight", "0")).opaque_weight == 0.0
    assert _train_config(parse("--opaque-weight", "0.3")).opaque_weight == 0.3
    assert default.max_gaussians == TrainConfig().max_gaussians
    assert _train_config(parse("--max-gaussians", "120000")).max_gaussians == 120_000
    assert (default.render_side, default.feature_side) == (TrainConfig().render_side, TrainConfig().feature_side)
    small = _train_config(parse("--max-side", "320"))
    assert (small.render_side, small.feature_side) == (320, 320)  # renders at most the feature side
    mixed = _train_config(parse("--max-side", "640", "--render-side", "320"))
    assert (mixed.render_side, mixed.feature_side) == (320, 640)
    for removed in ("--opacity-reg", "--opaque-threshold", "--flat-weight"):
        with pytest.raises(SystemExit):
            parse(removed, "0.1")
    with pytest.raises(SystemExit):
        parse("--max-gaussians", "0")
