"""Landmarks: XFeat keypoints of the mapping images lifted with the map's depth,
verified and fused over views, stored beside the map, and what Coarse matches."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gsplatloc.errors import GsplatlocError, MapError
from gsplatloc.evaluation.metrics import pose_error
from gsplatloc.features import get_extractor
from gsplatloc.localize import Localizer, LocalizerConfig
from gsplatloc.mapping import GaussianMap
from gsplatloc.mapping import landmarks as landmarks_module
from gsplatloc.mapping.landmarks import LANDMARKS_FILE, MIN_SUPPORT, Landmarks, build_landmarks


@pytest.fixture(scope="module")
def landmarks(room_map, room_scene):
    gm = room_map[0]
    return build_landmarks(gm, room_scene.mapping, get_extractor("cpu"), feature_side=256, progress=False)


def test_landmarks_lie_on_the_true_surfaces(landmarks, room_scene):
    """Against the generated room's exact depth: landmarks visible in a mapping view sit
    on the surface that view sees (relative depth error), and they are few and fused."""
    lm = landmarks
    meta = lm.meta
    assert 0 < meta["landmarks"] <= meta["verified"] <= meta["detected"]
    assert len(lm) == meta["landmarks"] and lm.desc.shape == (len(lm), 64)
    assert torch.allclose(lm.desc.norm(dim=1), torch.ones(len(lm)), atol=1e-4)
    assert int(lm.support.min()) >= MIN_SUPPORT
    errs = []
    xyz = lm.xyz.double().numpy()
    for f in room_scene.mapping[::4]:
        f = f.with_max_side(256)
        depth = f.load_depth()
        cam = f.camera
        Xc = xyz @ f.R.T + f.t
        z = Xc[:, 2]
        uv = (Xc @ cam.K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
        ok = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        d = depth[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
        vis = (d > 0) & (z[ok] < 1.1 * d)  # seen (not behind another surface)
        errs.append(np.abs(z[ok][vis] - d[vis]) / d[vis])
    errs = np.concatenate(errs)
    assert len(errs) > 200
    # measured on this 400-iteration map: median 0.6 %, 90th percentile 2.6 %
    assert np.median(errs) < 0.015 and np.percentile(errs, 90) < 0.06, (np.median(errs), np.percentile(errs, 90))


def test_merging_removes_duplicates(room_map, room_scene, monkeypatch):
    """The same point detected in several views becomes one landmark: more landmarks
    without merging, and none of the merged set has a twin in its voxel."""
    gm = room_map[0]
    ext = get_extractor("cpu")
    frames = room_scene.mapping[:8]
    merged = build_landmarks(gm, frames, ext, 256, progress=False)
    monkeypatch.setattr(landmarks_module, "MERGE_PX", 1e-6)
    unmerged = build_landmarks(gm, frames, ext, 256, progress=False)
    assert len(unmerged) > len(merged) > 0
    # the same verified landmarks went in; merging pools their supporting views (none
    # lost, some landmarks now seen from more views) and a merged landmark is triangulated
    # only when all its members were
    assert merged.meta["verified"] == unmerged.meta["verified"]
    assert int(merged.support.sum()) == int(unmerged.support.sum())
    assert int(merged.support.max()) > int(unmerged.support.max())
    assert 0 < int(merged.triangulated.sum()) <= int(unmerged.triangulated.sum())
    # every merged landmark is the mean of unmerged ones of its voxel: one lies within
    # the voxel's diagonal of it
    centres = torch.tensor(np.stack([f.center for f in frames]), dtype=unmerged.xyz.dtype)
    depth = float(torch.cdist(unmerged.xyz, centres).min(1).values.median())
    voxel = 2.0 * depth / float(frames[0].with_max_side(256).camera.K[0, 0])  # MERGE_PX px
    near = torch.cdist(merged.xyz, unmerged.xyz).min(1).values
    assert float(near.max()) <= 1.05 * 3 ** 0.5 * voxel, (float(near.max()), voxel)


def _merge_views() -> list:
    """One camera at the origin looking down +z, f = 100 px (what _merge reads of a view)."""
    z = torch.zeros(1)
    return [landmarks_module._View(K=torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), R=torch.eye(3),
                                   t=torch.zeros(3), width=100, height=100, depth=z, dense=z, center=torch.zeros(3),
                                   kp_uv=torch.zeros(0, 2), kp_desc=torch.zeros(0, 64))]


def test_merge_fuses_a_voxels_agreeing_landmarks():
    """_merge on known landmarks: three in one voxel with agreeing descriptors become one
    at their mean position, with the normalised mean descriptor, the sum of their support
    and triangulated only if all three were; a fourth in that voxel with another
    descriptor and a fifth with the same descriptor in another voxel stay as they are."""
    e = torch.eye(64)
    d = [e[0], F.normalize(e[0] + 0.2 * e[1], dim=0), F.normalize(e[0] + 0.2 * e[2], dim=0), e[5], e[0]]
    xyz = torch.tensor([[1.000, 1.000, 1.500], [1.004, 1.002, 1.503], [0.998, 1.003, 1.497],
                        [1.002, 0.999, 1.501], [1.300, 1.000, 1.500]])
    support = torch.tensor([3, 2, 1, 2, 1])
    tri = torch.tensor([True, True, False, True, False])
    views = _merge_views()
    # the voxel (MERGE_PX px at the median distance) holds the first four, not the fifth
    size = landmarks_module.MERGE_PX * float(xyz.norm(dim=1).median()) / 100.0
    cells = torch.floor(xyz / size).long()
    assert (cells[:4] == cells[0]).all() and not (cells[4] == cells[0]).all()
    m_xyz, m_desc, m_sup, m_tri = landmarks_module._merge(xyz, torch.stack(d), support, tri, views)
    assert len(m_xyz) == 3
    assert torch.allclose(m_xyz[0], xyz[:3].mean(0), atol=1e-6)
    assert torch.allclose(m_desc[0], F.normalize(d[0] + d[1] + d[2], dim=0), atol=1e-6)
    assert m_sup.tolist() == [6, 2, 1] and m_tri.tolist() == [False, True, False]
    assert torch.equal(m_xyz[1:], xyz[3:]) and torch.allclose(m_desc[1:], torch.stack(d[3:]))


def test_save_load_and_map_round_trip(room_map, landmarks, tmp_path):
    gm = room_map[0]
    dst = tmp_path / "map"
    shutil.copytree(room_map[1], dst)
    with_lm = GaussianMap(**gm.tensors(), meta=dict(gm.meta), landmarks=landmarks)
    with_lm.save(dst)
    meta = json.loads((dst / "map.json").read_text())
    assert meta["landmarks"]["count"] == len(landmarks) and meta["landmarks"]["file"] == LANDMARKS_FILE
    back = GaussianMap.load(dst)
    assert back.landmarks is not None and len(back.landmarks) == len(landmarks)
    assert torch.allclose(back.landmarks.xyz, landmarks.xyz)
    # stored as float16; build_landmarks already rounds to that precision, so a map
    # localizes the same in memory as saved and reloaded
    assert torch.equal(back.landmarks.desc, landmarks.desc)
    # a truncated landmarks file is a clear error, not a silent fallback
    p = dst / LANDMARKS_FILE
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(MapError, match="landmarks"):
        GaussianMap.load(dst)
    # saving a map without landmarks removes a stale file
    GaussianMap(**gm.tensors(), meta=dict(gm.meta)).save(dst)
    assert not p.exists() and GaussianMap.load(dst).landmarks is None


def test_coarse_with_landmarks_recovers_the_poses(room_map, room_scene, landmarks):
    gm = room_map[0]
    with_lm = GaussianMap(**gm.tensors(), meta=dict(gm.meta), landmarks=landmarks)
    loc_l = Localizer(with_lm, "cpu")
    loc_g = Localizer(with_lm, "cpu", LocalizerConfig(coarse_targets="gaussians"))
    assert loc_l.coarse_targets == "landmarks" and loc_g.coarse_targets == "gaussians"
    el, eg = [], []
    for f in room_scene.queries:
        for loc, errs in ((loc_l, el), (loc_g, eg)):
            r = loc.localize(f.load_image(), f.camera.K, variant="coarse")
            assert r.localized, r.reason
            errs.append(pose_error(r.R, r.t, f.R, f.t))
    tl = np.median([e[0] for e in el])
    rl = np.median([e[1] for e in el])
    tg = np.median([e[0] for e in eg])
    # 14 builds (seeds 0-1 x scalar/avx2/avx512, seed 2 x avx512; 1-2 threads;
    # benchmarks/trained_map_margins.py "coarse"): landmarks
    # 1.37-4.07 cm / 0.27-0.84 deg, Gaussians 5.19-12.87 cm, landmarks / Gaussians
    # 0.16-0.45; limits 12 cm / 2.5 deg and 1.8. On this map each seed draws its own
    # (the landmarks' gain is on the real scenes, README): this checks that the landmarks
    # localize at the Gaussians' level, not that they beat them here.
    assert tl < 0.12 and rl < 2.5, (tl, rl)
    assert tl < 1.8 * tg, (tl, tg)


def test_maps_without_landmarks_use_the_gaussians(room_map):
    gm = room_map[0]
    plain = GaussianMap(**gm.tensors(), meta=dict(gm.meta))
    assert Localizer(plain, "cpu").coarse_targets == "gaussians"
    with pytest.raises(GsplatlocError, match="no landmarks"):
        Localizer(plain, "cpu", LocalizerConfig(coarse_targets="landmarks"))


def test_landmarks_load_returns_none_without_a_file(tmp_path):
    assert Landmarks.load(tmp_path) is None


def test_triangulated_flag_round_trip_and_older_files(landmarks, tmp_path):
    """Which landmarks were triangulated is stored; a file written before the field
    existed loads with every landmark counted as precise."""
    lm = landmarks
    assert lm.triangulated is not None and lm.triangulated.dtype == torch.bool
    assert int(lm.triangulated.sum()) == lm.meta["triangulated"] and 0 < lm.meta["triangulated"] < len(lm)
    lm.save(tmp_path)
    back = Landmarks.load(tmp_path)
    assert torch.equal(back.triangulated, lm.triangulated) and torch.equal(back.precise(), lm.triangulated)
    with np.load(tmp_path / LANDMARKS_FILE) as z:
        old = {k: z[k] for k in ("xyz", "desc", "support")}
    np.savez_compressed(tmp_path / LANDMARKS_FILE, **old)
    back = Landmarks.load(tmp_path)
    assert back.triangulated is None and bool(back.precise().all()) and len(back) == len(lm)
    bad = dict(old, triangulated=np.ones(len(lm) + 1, np.uint8))
    np.savez_compressed(tmp_path / LANDMARKS_FILE, **bad)
    with pytest.raises(MapError, match="inconsistent"):
        Landmarks.load(tmp_path)
