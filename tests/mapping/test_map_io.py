"""Map files: exact PLY round trip, standard 3DGS fields, clear errors on bad files, a
version-1 map written by the first release's writer."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData

from gsplatloc.errors import MapError
from gsplatloc.mapping.gaussians import FORMAT_VERSION, GaussianMap

#: a version-1 map, its queries and the old code's render and poses (make_room_v1.py there)
ROOM_V1 = Path(__file__).resolve().parents[1] / "data" / "fixtures" / "room_v1"


def random_map(n=200, dim=64, deg=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    gm = GaussianMap.from_points(np.random.default_rng(seed).random((n, 3)),
                                 np.random.default_rng(seed).integers(0, 255, (n, 3)), sh_degree=deg,
                                 descriptor_dim=dim)
    gm.sh = torch.randn(gm.sh.shape, generator=g)
    gm.features = torch.randn(n, dim, generator=g)
    gm.quats = torch.randn(n, 4, generator=g)
    gm.opacity_logits = torch.randn(n, generator=g)
    gm.meta = {"scene": "unit", "units": "metres", "training": {"iterations": 3}}
    return gm


def test_round_trip_is_exact(tmp_path):
    gm = random_map()
    gm.save(tmp_path / "m")
    back = GaussianMap.load(tmp_path / "m")
    for k, v in gm.tensors().items():
        assert torch.equal(v, back.tensors()[k]), k
    meta = json.loads((tmp_path / "m" / "map.json").read_text())
    assert meta["descriptor"] == "xfeat" and meta["descriptor_dim"] == 64
    assert meta["num_gaussians"] == 200 and meta["units"] == "metres" and meta["scene"] == "unit"
    assert "format_version" in meta and meta["training"]["iterations"] == 3
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["map.json", "map.ply"]


def test_standard_3dgs_fields(tmp_path):
    gm = random_map(n=10, deg=3)
    gm.save(tmp_path)
    v = PlyData.read(str(tmp_path / "map.ply"))["vertex"]
    names = [p.name for p in v.properties]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                + [f"f_rest_{i}" for i in range(45)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
                + [f"feat_{i}" for i in range(64)])
    assert names == expected
    # 3DGS stores f_rest channel-major: all R coefficients, then G, then B
    assert np.allclose(v["f_rest_0"], gm.sh[:, 1, 0].numpy())
    assert np.allclose(v["f_rest_15"], gm.sh[:, 1, 1].numpy())
    assert np.allclose(v["f_rest_1"], gm.sh[:, 2, 0].numpy())
    assert np.allclose(v["scale_0"], gm.log_scales[:, 0].numpy())  # log scales, logit opacity
    assert np.allclose(v["opacity"], gm.opacity_logits.numpy())


@pytest.mark.parametrize("keep", [0.999, 0.5, 0.02])
def test_truncated_file_is_a_clear_error(tmp_path, keep):
    random_map().save(tmp_path)
    data = (tmp_path / "map.ply").read_bytes()
    (tmp_path / "map.ply").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(MapError, match="truncated or corrupt"):
        GaussianMap.load(tmp_path)


def test_missing_and_mismatched(tmp_path):
    with pytest.raises(MapError, match="not found"):
        GaussianMap.load(tmp_path / "nothing")
    random_map(dim=32).save(tmp_path / "d32")
    with pytest.raises(MapError, match="descriptor dimension 32"):
        GaussianMap.load(tmp_path / "d32")
    random_map().save(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "map.json").read_text())
    meta["num_gaussians"] = 5
    (tmp_path / "m" / "map.json").write_text(json.dumps(meta))
    with pytest.raises(MapError, match="map.json says 5"):
        GaussianMap.load(tmp_path / "m")
    (tmp_path / "m" / "map.json").write_text("{not json")
    with pytest.raises(MapError, match="corrupt map.json"):
        GaussianMap.load(tmp_path / "m")


def test_plain_3dgs_ply_is_rejected(tmp_path):
    from plyfile import PlyElement
    arr = np.zeros(3, dtype=[(f, "f4") for f in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                                               "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "map.ply"))
    with pytest.raises(MapError, match="without feat_"):
        GaussianMap.load(tmp_path)


def test_failed_save_leaves_previous_map_intact(tmp_path, monkeypatch):
    good = random_map(seed=1)
    good.save(tmp_path)
    before = (tmp_path / "map.ply").read_bytes()
    import gsplatloc.mapping.gaussians as G

    def boom(gm, path):
        path.write_bytes(b"ply\npartial")
        raise KeyboardInterrupt

    monkeypatch.setattr(G, "_write_ply", boom)
    with pytest.raises(KeyboardInterrupt):
        random_map(seed=2).save(tmp_path)
    assert (tmp_path / "map.ply").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.json", "map.ply"]
    GaussianMap.load(tmp_path)


def test_render_side_reads_either_training_key():
    gm = random_map(n=10)
    assert gm.render_side is None
    gm.meta["training"] = {"render_side": 320}
    assert gm.render_side == 320
    gm.meta["training"] = {"max_side": 480}  # the name in map.json files written before 1.0
    assert gm.render_side == 480


def test_map_json_with_pre_1_0_training_fields_loads_and_localizes(room_map, room_scene, tmp_path):
    """Older map.json files name the render / feature sides ``max_side`` / ``feature_max_side``
    and record settings since removed: such a map loads, gives the localizer its render
    side and localizes exactly as the same map written with the new names."""
    import shutil

    from gsplatloc.localize import Localizer

    folders = {}
    for kind in ("old", "new"):
        folders[kind] = tmp_path / kind
        shutil.copytree(room_map[1], folders[kind])
        meta = json.loads((folders[kind] / "map.json").read_text())
        tr = meta["training"]
        assert tr.pop("render_side") == 256 and tr.pop("feature_side") == 256
        if kind == "old":
            tr.update(max_side=128, feature_max_side=256, feature_loss="subset", feature_init="sample",
                      opacity_reg=0.0, opaque_threshold=1.0, flat_weight=0.0)
        else:
            tr.update(render_side=128, feature_side=256)
        (folders[kind] / "map.json").write_text(json.dumps(meta))
    frame = room_scene.queries[0]
    poses = {}
    for kind, folder in folders.items():
        gm = GaussianMap.load(folder)
        assert gm.render_side == 128
        loc = Localizer(gm, device="cpu")
        assert loc.config.warp_max_side == 128
        r = loc.localize(frame.load_image(), frame.camera.K, variant="fine")
        assert r.localized, kind
        poses[kind] = (r.R, r.t)
    assert np.array_equal(poses["old"][0], poses["new"][0]) and np.array_equal(poses["old"][1], poses["new"][1])


def _viewmat(R, t) -> torch.Tensor:
    """[4,4] world-to-camera from nested lists R [3][3], t [3]."""
    m = torch.eye(4)
    m[:3, :3], m[:3, 3] = torch.tensor(R), torch.tensor(t)
    return m


def test_version_1_map_from_the_first_writer_renders_and_localizes():
    """tests/data/fixtures/room_v1/map was written by ``GaussianMap.save`` of commit 72c7395
    (72c73958d818, the last commit writing format version 1) through
    tests/data/fixtures/make_room_v1.py: the test room trained as the tests then did, cut
    to the 1000 Gaussians seen from query 5 (SH degree 1). The current code reads it as
    the current version without landmarks, renders the query's view as that commit did,
    and localizes the query (matching the Gaussians' features) near the truth."""
    from gsplatloc.data.imageio import read_image
    from gsplatloc.evaluation.metrics import pose_error
    from gsplatloc.localize import Localizer

    info = json.loads((ROOM_V1 / "fixture.json").read_text())
    assert json.loads((ROOM_V1 / "map" / "map.json").read_text())["format_version"] == 1
    gm = GaussianMap.load(ROOM_V1 / "map")
    assert len(gm) == 1000 and gm.sh_degree == 1 and gm.landmarks is None
    assert gm.meta["format_version"] == FORMAT_VERSION and gm.render_side == 256

    r = info["render"]
    rgb = gm.render(_viewmat(r["R"], r["t"]), torch.tensor(r["K"]), r["width"], r["height"]).rgb
    ref = torch.from_numpy(read_image(ROOM_V1 / r["image"])).float() / 255.0
    mse = float(((rgb.clamp(0, 1) - ref) ** 2).mean())
    assert 10 * np.log10(1.0 / max(mse, 1e-12)) > 40.0, mse  # 8-bit rounding of the same render

    loc = Localizer(gm, device="cpu")
    for q in info["queries"]:
        res = loc.localize(read_image(ROOM_V1 / q["image"]), np.array(q["K"]), variant="fine")
        assert res.localized, (q["image"], res.reason)
        dt, dr = pose_error(res.R, res.t, np.array(q["R"]), np.array(q["t"]))
        assert dt < 0.05 and dr < 1.5, (q["image"], dt, dr)  # the first release's: 3.4 cm, 0.6 degrees
