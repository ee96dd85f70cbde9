"""The viewer (gsplatloc/viewer, docs/viewer.md) on the session's room map: the scene a
real viser server holds (splats, frusta and their poses, error lines, failure labels),
the panel and the live hook through its Python API, then the page in headless Chromium."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

viser = pytest.importorskip("viser", reason="the viewer extra is not installed (pip install 'gsplatloc[viewer]')")

from gsplatloc.geometry import camera_center, rotmat_to_quat  # noqa: E402
from gsplatloc.viewer.app import Viewer  # noqa: E402
from gsplatloc.viewer.records import FAILED_COLOR, GT_COLOR  # noqa: E402
from gsplatloc.viewer.splats import select_splats  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")


def same_rotation(wxyz, R_c2w) -> bool:
    q = rotmat_to_quat(R_c2w)
    return abs(abs(float(np.dot(np.asarray(wxyz, dtype=np.float64), q))) - 1) < 1e-5


@pytest.fixture(scope="module")
def room_run(room_scene, room_localizer, tmp_path_factory):
    """Coarse results of the room's queries as a report and a poses file; the last
    localized query is held out of the poses file (listed as unlocalized) so that a
    failure is on show."""
    from gsplatloc.evaluation.evaluate import evaluate, write_json

    out = tmp_path_factory.mktemp("viewer")
    report, results = evaluate(room_localizer, room_scene, ["coarse"], progress=False, return_results=True)
    write_json(report, out / "REPORT.json")
    res = results["coarse"]
    held = [r for r in res if r.localized][-1].name
    poses = {r.name: r for r in res if r.localized and r.name != held}
    (out / "POSES.txt").write_text("".join(r.pose_line() + "\n" for r in poses.values()))
    failed = {r.name: r.reason for r in res if not r.localized} | {held: "held out by the test"}
    (out / "POSES.unlocalized.txt").write_text("# queries that were NOT localized: name reason\n"
                                               + "".join(f"{n} {why}\n" for n, why in failed.items()))
    return out, poses, failed


@pytest.fixture(scope="module")
def viewer(room_map, room_scene, room_run):
    out, _, _ = room_run
    v = Viewer(room_map[1], scene=room_scene, poses=[f"coarse={out / 'POSES.txt'}"], report=out / "REPORT.json",
               host="127.0.0.1", port=0)
    yield v
    v.close()


def test_splats_served(viewer, room_map):
    gmap = room_map[0]
    handle = viewer.handles["/map/gaussians"]
    expected = select_splats(gmap.opacities.numpy(), gmap.log_scales.numpy(), 300_000)
    assert handle.buffer.shape == (len(expected), 8)  # viser's packed splats, one row each
    np.testing.assert_allclose(handle.centers, gmap.means.numpy()[expected], atol=1e-6)
    assert viewer.splats.num_total == len(gmap)
    # descriptor colouring through the GUI checkbox, and back
    rgb_before = handle.rgbs.copy()
    viewer.panel.feature_box.value = True
    assert np.abs(handle.rgbs.astype(int) - (viewer.splats.feature_rgbs * 255).round().astype(int)).max() <= 1
    assert not np.array_equal(handle.rgbs, rgb_before)
    viewer.set_feature_colors(False)
    assert np.array_equal(handle.rgbs, rgb_before)


def test_level_of_detail(room_map):
    gmap = room_map[0]
    with Viewer(gmap, port=0, max_splats=500) as v:
        h = v.handles["/map/gaussians"]
        assert h.buffer.shape[0] == 500
        op = gmap.opacities.numpy()
        kept = set(v.splats.index.tolist())  # the most opaque Gaussian always survives
        assert int(np.argmax(op * np.exp(np.sort(gmap.log_scales.numpy(), 1)[:, 1:].sum(1)))) in kept


def test_frusta_and_poses(viewer, room_scene, room_run):
    _, poses, failed = room_run
    h = viewer.handles
    mapping = sorted(k for k in h if k.startswith("/cameras/mapping/"))
    assert len(mapping) == len(room_scene.mapping)
    for k, f in zip(mapping, room_scene.mapping):
        np.testing.assert_allclose(h[k].position, f.center, atol=1e-6)
        assert same_rotation(h[k].wxyz, f.R.T)
        assert h[k].image is not None and max(h[k].image.shape[:2]) == viewer.thumb_side
    for f in room_scene.queries:
        q = viewer.queries[f.name]
        gt = h[f"/queries/gt/{q.key}"]
        np.testing.assert_allclose(gt.position, f.center, atol=1e-6)
        assert same_rotation(gt.wxyz, f.R.T)
        est_key, line_key, label_key = (f"/estimates/coarse/{q.key}", f"/estimates/coarse/error/{q.key}",
                                        f"/estimates/coarse/failed/{q.key}")
        if f.name in poses:
            r = poses[f.name]
            np.testing.assert_allclose(h[est_key].position, camera_center(r.R, r.t), atol=1e-5)
            assert same_rotation(h[est_key].wxyz, r.R.T)
            np.testing.assert_allclose(h[line_key].points[0], [camera_center(r.R, r.t), f.center], atol=1e-5)
            assert label_key not in h and tuple(gt.color) == GT_COLOR
        else:
            assert f.name in failed and est_key not in h and line_key not in h
            assert "not localized" in h[label_key].text
            assert tuple(gt.color) == FAILED_COLOR


def test_query_panel(viewer, room_run):
    _, poses, failed = room_run
    import json

    report = json.loads((room_run[0] / "REPORT.json").read_text())["variants"]["coarse"]
    numbers = {q["name"]: q for q in report["per_query"]}
    name = next(iter(poses))
    info = viewer.select_query(name)
    assert info["variant"] == "coarse" and info["localized"] and info["rendered"]
    assert math.isclose(info["translation_cm"], numbers[name]["translation_cm"], rel_tol=1e-4, abs_tol=1e-4)
    assert info["num_inliers"] == numbers[name]["num_inliers"]
    assert viewer.panel.query_dd.value == name
    img, render, diff = viewer.panel.img_query.image, viewer.panel.img_render.image, viewer.panel.img_diff.image
    assert img.shape == render.shape == diff.shape and max(img.shape[:2]) == viewer.panel_side
    assert render.std() > 5 and diff.mean() < 128  # a real render, close to the image
    bad = next(iter(failed))
    info = viewer.select_query(bad)
    assert info["localized"] is False and info["reason"] == failed[bad] and not info["rendered"]
    assert "not localized" in viewer.panel.info.content


def test_live_hook(viewer, room_scene):
    f = room_scene.queries[0]
    est = viewer.add_estimate(f.name, f.R, f.t + np.array([0.02, 0, 0]), variant="live", num_inliers=99, time_s=0.1)
    assert math.isclose(est.translation_cm, 2.0, rel_tol=1e-6) and est.rotation_deg < 1e-6
    q = viewer.queries[f.name]
    h = viewer.handles[f"/estimates/live/{q.key}"]
    np.testing.assert_allclose(h.position, camera_center(f.R, f.t + np.array([0.02, 0, 0])), atol=1e-6)
    assert "live" in viewer.panel.variant_dd.options
    # a query the scene does not have: drawn with its own intrinsics and image
    img = f.load_image()
    viewer.add_estimate("phone.jpg", f.R, f.t, variant="live", K=f.K, image=img)
    assert "phone.jpg" in viewer.panel.query_dd.options
    assert viewer.handles[f"/estimates/live/{viewer.queries['phone.jpg'].key}"].image is not None
    assert np.isnan(viewer.estimates["live"]["phone.jpg"].translation_cm)  # no ground truth
    assert viewer.select_query("phone.jpg", "live")["rendered"]
    viewer.add_estimate("phone.jpg", None, None, variant="live", reason="too few PnP inliers")
    assert f"/estimates/live/{viewer.queries['phone.jpg'].key}" not in viewer.handles
    viewer.clear_estimates("live")
    assert "live" not in viewer.estimates and not any(k.startswith("/estimates/live/") for k in viewer.handles)


@pytest.mark.skipif(not CHROMIUM.exists(), reason="headless Chromium (/usr/bin/chromium, Debian's chromium "
                                                   "package) is not installed; .ci/run installs it")
def test_page_renders_in_chromium(viewer, tmp_path):
    from headless_chromium import Chromium, wait_rendered

    with Chromium(1280, 800) as browser:
        browser.goto(viewer.url)
        assert browser.wait_for_text("Gaussians shown", timeout=60), browser.console[-5:]
        png, std = wait_rendered(browser, min_std=10.0, timeout=60)
        (tmp_path / "viewer.png").write_bytes(png)
        assert std >= 10.0, f"the canvas looks blank (grey-level std {std:.1f}); screenshot in {tmp_path}"
        assert len(viewer.server.get_clients()) >= 1
