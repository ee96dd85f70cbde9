"""The pose confidence (gsplatloc.localize.confidence): two generated rooms of different
seeds, layouts and disjoint texture sets are different places, so neither room's images
localize against the other's map; each room's own queries stay localized and right; a
wrong pose scores below the threshold; every output carries the confidence."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from helpers import ROOM, TRAIN

from gsplatloc.evaluation.metrics import pose_error
from gsplatloc.localize import LocalizerConfig

THRESHOLD = LocalizerConfig().min_confidence
#: "right" for the rooms' own queries (metres, degrees), as the benchmark's
RIGHT_T, RIGHT_R = 0.25, 2.0
#: the second room: another seed (layout, trajectory) and texture set "B" (no photo of "A")
OTHER_SEED, OTHER_TEXTURES = 5, "B"


@pytest.fixture(scope="session")
def other_room(tmp_path_factory):
    """(scene, localizer) of the second room, its map trained as conftest's room_map."""
    from gsplatloc.data import load_scene
    from gsplatloc.localize import Localizer
    from gsplatloc.mapping import TrainConfig, build_map
    from gsplatloc.synthetic import make_scene

    root = tmp_path_factory.mktemp("other_room")
    scene = load_scene(make_scene(root / "scene", seed=OTHER_SEED, textures=OTHER_TEXTURES, **ROOM))
    torch.manual_seed(0)
    gm = build_map(scene, TrainConfig(**TRAIN, seed=0), out=root / "map", progress=False)
    return scene, Localizer(gm, device="cpu")


def _right(res, frame) -> bool:
    dt, dr = pose_error(res.R, res.t, frame.R, frame.t) if res.localized else (np.inf, np.inf)
    return dt < RIGHT_T and dr < RIGHT_R


def test_the_texture_sets_share_no_photo():
    from gsplatloc.synthetic.textures import TEXTURE_SETS, TEXTURES, TEXTURES_B

    files_a = {TEXTURES[k][0] for k in TEXTURE_SETS["A"].keys}
    files_b = {TEXTURES_B[k][0] for k in TEXTURE_SETS["B"].keys}
    assert files_a and files_b and not files_a & files_b


@pytest.mark.parametrize("direction", ["room images on the other map", "other images on the room map"])
def test_images_of_the_other_room_are_not_localized(direction, room_scene, room_localizer, other_room):
    other_scene, other_loc = other_room
    scene, loc = (room_scene, other_loc) if direction.startswith("room") else (other_scene, room_localizer)
    accepted = []
    for f in scene.queries + scene.mapping:
        for v, r in loc.localize_variants(f.load_image(), f.camera.K, ("coarse", "base"), name=f.name).items():
            assert 0.0 <= r.confidence <= 1.0
            if r.localized:
                accepted.append((f.name, v, round(r.confidence, 3)))
    assert not accepted, accepted


def test_own_queries_stay_localized_and_right(room_scene, room_evaluation, other_room):
    other_scene, other_loc = other_room
    for f, r in zip(room_scene.queries, room_evaluation[1]["base"]):
        assert r.localized and _right(r, f) and r.confidence >= THRESHOLD, (f.name, r.reason, r.confidence)
    for f in other_scene.queries:
        r = other_loc.localize(f.load_image(), f.camera.K, "base", name=f.name)
        assert r.localized and _right(r, f) and r.confidence >= THRESHOLD, (f.name, r.reason, r.confidence)


def test_another_frames_pose_scores_below_the_threshold(room_scene, room_localizer, room_evaluation):
    for f, r in zip(room_scene.queries, room_evaluation[1]["base"]):
        far = [g for g in room_scene.mapping if pose_error(g.R, g.t, f.R, f.t)[0] > RIGHT_T]
        nearest = min(far, key=lambda g: pose_error(g.R, g.t, f.R, f.t)[0])
        img, matches = f.load_image(), r.diagnostics["matches"]
        own, _ = room_localizer.score_pose(img, f.camera.K, r.R, r.t, matches=matches)
        wrong, sig = room_localizer.score_pose(img, f.camera.K, nearest.R, nearest.t, matches=matches)
        assert own == pytest.approx(r.confidence, abs=1e-6) and own >= THRESHOLD
        assert wrong < THRESHOLD, (f.name, nearest.name, wrong, sig)


def test_a_refused_pose_says_its_confidence(room_scene, room_map):
    from gsplatloc.localize import Localizer

    loc = Localizer(room_map[0], device="cpu", config=LocalizerConfig(min_confidence=1.0))
    f = room_scene.queries[0]
    r = loc.localize(f.load_image(), f.camera.K, "coarse", name=f.name)
    assert not r.localized and r.R is None
    assert r.reason == f"low confidence {r.confidence:.2f} < 1.00" and 0.0 < r.confidence < 1.0


def test_confidence_in_the_report_and_the_poses_files(room_scene, room_map, room_evaluation, tmp_path):
    from gsplatloc.cli.parser import main

    report = room_evaluation[0]
    for block in report["variants"].values():
        for q in block["per_query"]:
            assert isinstance(q["confidence"], float) and 0.0 <= q["confidence"] <= 1.0
    out = tmp_path / "POSES.txt"
    assert main(["localize", str(room_map[1]), str(room_scene.root), "--out", str(out), "--device", "cpu",
                 "--variant", "coarse"]) == 0
    lines = [ln.split() for ln in (tmp_path / "POSES.confidence.txt").read_text().splitlines()]
    assert [ln[0] for ln in lines] == [f.name for f in room_scene.queries]
    assert all(THRESHOLD <= float(c) <= 1.0 for _, c in lines)
    assert all(len(ln.split()) == 8 for ln in out.read_text().splitlines())  # hloc's format unchanged


def test_confidence_in_the_http_answer(room_scene, room_localizer):
    import cv2
    import httpx

    from gsplatloc.serve import ServeConfig, ServerThread, create_app

    f = room_scene.queries[0]
    ok, png = cv2.imencode(".png", cv2.cvtColor(f.load_image(), cv2.COLOR_RGB2BGR))
    K = f.camera.K
    data = {"intrinsics": f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"}
    with ServerThread(create_app(room_localizer, ServeConfig(warmup=False))) as srv:
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            body = c.post("/v1/localize", files={"image": ("q.png", png.tobytes(), "image/png")}, data=data).json()
    assert body["localized"] and isinstance(body["confidence"], float), json.dumps(body)[:300]
    assert THRESHOLD <= body["confidence"] <= 1.0
