"""The bad-input matrix: every damaged or unusual input gets its expected outcome.

A clear one-line error (API: GsplatlocError; CLI: ``error: ...`` and exit 2), or an
explicit "not localized" with a reason, or, for photos that are merely stored or held
differently (EXIF orientation, a camera rolled 90 degrees), a pose as good as the
upright photo's. All inputs are generated here from the generated room's queries.
"""
from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from gsplatloc.cli import main
from gsplatloc.data import read_image
from gsplatloc.data.imageio import decode_image
from gsplatloc.errors import GsplatlocError, MapError, SceneError
from gsplatloc.evaluation.metrics import pose_error
from gsplatloc.geometry import rot90_camera
from gsplatloc.mapping import GaussianMap
from gsplatloc.mapping.gaussians import FORMAT_VERSION

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _intr(K) -> str:
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


def _jpeg(img: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95, **save)
    return buf.getvalue()


#: how far a turned or EXIF-rotated copy of the best upright query may land beyond twice the
#: upright error: the copy is another JPEG (other blocks, other keypoints), and the upright
#: error is the best of 6 queries (0.12 cm on seed 6 of the test map, where the EXIF copy
#: landed 1.69 cm / 0.27 deg away). A wrongly oriented image does not localize, or lands
#: metres off.
TURNED_CM, TURNED_DEG = 3.0, 0.6


@pytest.fixture(scope="module")
def query(room_scene, room_localizer):
    """The generated-room query that Base localizes best upright, its JPEG round trip
    (the baseline every transformed photo is held against) and that baseline's error."""
    best = None
    for f in room_scene.queries:
        img = decode_image(_jpeg(f.load_image()))
        r = room_localizer.localize(img, f.camera.K, variant="base")
        err = pose_error(r.R, r.t, f.R, f.t)
        if r.localized and (best is None or err[0] < best[2][0]):
            best = (f, img, err)
    assert best is not None, "no generated-room query localized upright"
    return best


# --------------------------------------------------------------------------- damaged files


@pytest.mark.parametrize("keep", [1 / 3, 2 / 3, 0.97])
def test_truncated_jpeg_is_refused(query, tmp_path, keep):
    data = _jpeg(query[0].load_image())
    path = tmp_path / "cut.jpg"
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(SceneError, match="truncated") as e:
        read_image(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)
    with pytest.raises(SceneError, match="truncated"):
        decode_image(path.read_bytes(), "upload.jpg")


def test_corrupt_png_is_refused(tmp_path):
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    data[len(data) // 2: len(data) // 2 + 64] = b"\x00" * 64  # damage inside the IDAT data
    path = tmp_path / "bad.png"
    path.write_bytes(bytes(data))
    with pytest.raises(SceneError, match="corrupt|truncated|unreadable"):
        read_image(path)


@pytest.mark.parametrize("content, match", [
    (None, "not found"), (b"", "unreadable"), (b"hello, not an image\n", "unreadable"),
])
def test_missing_empty_and_non_image_files(tmp_path, content, match):
    path = tmp_path / "x.jpg"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SceneError, match=match) as e:
        read_image(path)
    assert "\n" not in str(e.value)


def test_decompression_bomb_is_refused(monkeypatch):
    import gsplatloc.data.imageio as io_mod

    monkeypatch.setattr(io_mod, "MAX_IMAGE_PIXELS", 32 * 32 - 1)
    with pytest.raises(SceneError, match="too large"):
        decode_image(_jpeg(np.zeros((32, 32, 3), np.uint8)), "big.jpg")


@pytest.mark.parametrize("mode", ["I;16", "L", "P", "RGBA", "LA"])
def test_sample_types_are_converted(tmp_path, mode):
    rgb = np.random.default_rng(1).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    im = Image.fromarray(rgb)
    if mode == "I;16":
        im = Image.fromarray((rgb[:, :, 0].astype(np.uint16) * 257))
    elif mode == "P":
        im = im.convert("P")
    else:
        im = im.convert(mode)
    path = tmp_path / f"img_{mode.replace(';', '')}.png"
    im.save(path)
    out = read_image(path)
    assert out.shape == (20, 30, 3) and out.dtype == np.uint8 and out.flags.writeable
    if mode == "I;16":
        assert np.array_equal(out[:, :, 0], rgb[:, :, 0])  # 16-bit scaled by 1/257, exactly
    if mode == "RGBA":
        assert np.array_equal(out, rgb)  # opaque alpha composites to the colours themselves


# --------------------------------------------------------------------------- photos as they come


def test_exif_rotated_photo_localizes_like_the_upright_one(query, room_localizer, tmp_path):
    f, upright, (dt0, dr0) = query
    # a phone stores the pixels sideways and says so in the EXIF orientation tag (6: the
    # viewer turns the stored image 90 degrees clockwise to show it)
    stored = np.ascontiguousarray(np.rot90(upright, 1))
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "phone.jpg"
    path.write_bytes(_jpeg(stored, exif=exif.tobytes()))
    img = read_image(path)
    assert img.shape == upright.shape  # upright again
    assert np.abs(img.astype(int) - upright.astype(int)).mean() < 3  # same pixels, up to JPEG
    from gsplatloc.data.imageio import image_size

    assert image_size(path) == (upright.shape[1], upright.shape[0])  # the header agrees
    r = room_localizer.localize(img, f.camera.K, variant="base")
    dt, dr = pose_error(r.R, r.t, f.R, f.t)
    assert r.localized, r.reason
    assert dt <= max(2 * dt0, TURNED_CM / 100) and dr <= max(2 * dr0, TURNED_DEG), (dt, dr, dt0, dr0)


@pytest.mark.parametrize("turns", [1, 3])
def test_portrait_query_is_localized_by_the_roll_search(query, room_localizer, turns):
    f, upright, (dt0, dr0) = query
    img = np.ascontiguousarray(np.rot90(upright, turns))  # the camera itself rolled
    K, Rr, w, h = rot90_camera(f.camera.K, upright.shape[1], upright.shape[0], turns)
    assert (w, h) == (img.shape[1], img.shape[0])
    r = room_localizer.localize(img, K, variant="base")
    assert r.localized, r.reason
    assert r.diagnostics["roll_quarter_turns"] == (4 - turns) % 4  # it turned the photo back
    # the pose is the rolled camera's own: the same centre, the rotation turned by Rr
    dt, dr = pose_error(r.R, r.t, Rr @ f.R, Rr @ f.t)
    assert dt <= max(2 * dt0, TURNED_CM / 100) and dr <= max(2 * dr0, TURNED_DEG), (dt, dr, dt0, dr0)


def test_upright_query_does_not_run_the_roll_search(query, room_localizer):
    f, upright, _ = query
    r = room_localizer.localize(upright, f.camera.K, variant="coarse")
    assert r.localized and "roll_tried" not in r.diagnostics


def test_rot90_camera_maps_pixels_exactly():
    K = np.array([[500.0, 0, 300.0], [0, 480.0, 210.0], [0, 0, 1]])
    X = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 3.0]])
    uv = (X @ K.T)[:, :2] / X[:, 2:]
    for k in range(4):
        K2, Rr, w, h = rot90_camera(K, 640, 400, k)
        X2 = X @ Rr.T
        uv2 = (X2 @ K2.T)[:, :2] / X2[:, 2:]
        expect = uv.copy()
        W = 640.0
        for _ in range(k):  # one CCW turn: (u, v) -> (v, W - u)
            expect = np.stack([expect[:, 1], W - expect[:, 0]], 1)
            W = 400.0 if W == 640.0 else 640.0
        assert np.allclose(uv2, expect), k
        assert (w, h) == ((640, 400) if k % 2 == 0 else (400, 640))


# --------------------------------------------------------------------------- hopeless queries


@pytest.mark.parametrize("kind", ["uniform", "noise", "tiny", "half_blank"])
def test_hopeless_queries_are_not_localized(query, room_localizer, kind):
    f, upright, _ = query
    H, W = upright.shape[:2]
    rng = np.random.default_rng(0)
    K = f.camera.K
    if kind == "uniform":
        img = np.full_like(upright, 128)
    elif kind == "noise":
        img = rng.integers(0, 255, upright.shape, dtype=np.uint8)
    elif kind == "tiny":
        img, K = upright[:8, :8].copy(), np.array([[8.0, 0, 4.0], [0, 8.0, 4.0], [0, 0, 1]])
    else:  # another place's half above a grey fill (what a cut upload decoded leniently looks like)
        img = np.full_like(upright, 128)
        img[: H // 3] = rng.integers(0, 255, (H // 3, W, 3), dtype=np.uint8)
    if kind == "tiny":  # too small for the feature extractor: may be refused outright, in one line
        try:
            r = room_localizer.localize(img, K, variant="base")
        except GsplatlocError as e:
            assert "\n" not in str(e) and "too small" in str(e), str(e)
            return
    else:  # a full-size image is never refused: it is reported as not localized
        r = room_localizer.localize(img, K, variant="base")
    assert not r.localized and r.reason and r.R is None


def test_blank_query_pixels_do_not_count_in_verification(query, room_localizer):
    """A pose cannot pass the photometric check on a blank part of the query: with the
    lower two thirds grey-filled, the score is computed on the top third alone."""
    from gsplatloc.localize.result import StageTimer
    from gsplatloc.localize.verify import query_content_mask

    f, upright, _ = query
    H = upright.shape[0]
    cut = upright.copy()
    cut[H // 3:] = 128
    mask = query_content_mask(torch_grey(cut))
    assert not mask[H // 3 + 3:].any() and mask[: H // 3 - 3].float().mean() > 0.5
    timer = StageTimer(room_localizer.device)
    K = f.camera.K
    s_true = room_localizer.verify(upright, f.R, f.t, K, timer)
    s_cut = room_localizer.verify(cut, f.R, f.t, K, timer)
    assert s_true >= room_localizer.config.verify_ncc and s_cut > 0.3  # the top third still agrees
    blank = np.full_like(upright, 128)
    assert room_localizer.verify(blank, f.R, f.t, K, timer) == -1.0  # nothing to score: fails


def torch_grey(img: np.ndarray):
    import torch

    return torch.from_numpy(img).float().mean(-1) / 255.0


@pytest.mark.parametrize("bad", ["1,2,3", "a,b,c,d", "nan,500,320,240", "-500,500,320,240", "500,500,1e6,240",
                                 "500,500,-1,240"])
def test_bad_intrinsics_are_listed_not_localized(room_map, query, tmp_path, bad, capsys):
    f, upright, _ = query
    img = tmp_path / "q.png"
    Image.fromarray(upright).save(img)
    out = tmp_path / "poses.txt"
    code = main(["localize", str(room_map[1]), str(img), f"--intrinsics={bad}", "--out", str(out), "--device", "cpu"])
    assert code == 1  # nothing localized
    listed = (tmp_path / "poses.unlocalized.txt").read_text().splitlines()
    assert len(listed) == 2 and listed[1].startswith("q.png ") and "intrinsics" in listed[1].lower()


# --------------------------------------------------------------------------- the CLI over a damaged upload


def test_cli_lists_a_truncated_jpeg_as_not_localized(room_map, query, tmp_path, capsys):
    f, upright, _ = query
    good, cut = tmp_path / "good.jpg", tmp_path / "cut.jpg"
    data = _jpeg(upright)
    good.write_bytes(data)
    cut.write_bytes(data[: len(data) // 3])
    out = tmp_path / "poses.txt"
    code = main(["localize", str(room_map[1]), str(good), str(cut), "--intrinsics", _intr(f.camera.K),
                 "--out", str(out), "--device", "cpu"])
    assert code == 0
    poses = out.read_text().splitlines()
    assert [ln.split()[0] for ln in poses] == ["good.jpg"]
    listed = (tmp_path / "poses.unlocalized.txt").read_text().splitlines()[1:]
    assert len(listed) == 1 and listed[0].startswith("cut.jpg ") and "truncated" in listed[0]
    assert "Traceback" not in capsys.readouterr().err


def test_unwritable_out_fails_before_any_work(room_map, query, tmp_path, capsys):
    f, upright, _ = query
    img = tmp_path / "q.png"
    Image.fromarray(upright).save(img)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    missing_map = tmp_path / "no_map_here"  # would fail later: the out path must fail first
    code = main(["localize", str(missing_map), str(img), "--intrinsics", _intr(f.camera.K),
                 "--out", str(blocker / "poses.txt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and "cannot write" in err[0]
    code = main(["evaluate", str(missing_map), str(tmp_path), "--out", str(blocker / "r.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot write" in err[0]


# --------------------------------------------------------------------------- maps


def test_map_from_a_newer_format_is_refused(room_map, tmp_path):
    src = room_map[1]
    dst = tmp_path / "map"
    shutil.copytree(src, dst)
    meta = json.loads((dst / "map.json").read_text())
    meta["format_version"] = 99
    (dst / "map.json").write_text(json.dumps(meta))
    with pytest.raises(MapError) as e:
        GaussianMap.load(dst)
    msg = str(e.value)
    assert "\n" not in msg and "99" in msg and f"version {FORMAT_VERSION}" in msg


@pytest.mark.parametrize("version", [None, 1])
def test_version_1_maps_load(room_map, tmp_path, version):
    dst = tmp_path / "map"
    shutil.copytree(room_map[1], dst)
    meta = json.loads((dst / "map.json").read_text())
    if version is None:
        meta.pop("format_version")  # the first release's files may lack it
    else:
        meta["format_version"] = version
    (dst / "map.json").write_text(json.dumps(meta))
    gm = GaussianMap.load(dst)
    assert len(gm) == len(room_map[0]) and gm.meta["format_version"] == FORMAT_VERSION


@pytest.mark.parametrize("value", ["1", 0, -3, 1.5, True])
def test_invalid_format_version_is_refused(room_map, tmp_path, value):
    dst = tmp_path / "map"
    shutil.copytree(room_map[1], dst)
    meta = json.loads((dst / "map.json").read_text())
    meta["format_version"] = value
    (dst / "map.json").write_text(json.dumps(meta))
    with pytest.raises(MapError, match="format_version"):
        GaussianMap.load(dst)


def test_missing_and_truncated_maps(room_map, tmp_path):
    with pytest.raises(MapError, match="not found"):
        GaussianMap.load(tmp_path / "nothing")
    dst = tmp_path / "map"
    shutil.copytree(room_map[1], dst)
    ply = dst / "map.ply"
    ply.write_bytes(ply.read_bytes()[: ply.stat().st_size // 2])
    with pytest.raises(MapError) as e:
        GaussianMap.load(dst)
    assert "\n" not in str(e.value)
