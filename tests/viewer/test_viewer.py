"""The viewer (gsplatloc/viewer, docs/viewer.md) on the session's room map: the scene a
real viser server holds (splats, frusta and their poses, error lines, failure labels),
the panel and the live hook through its Python API, then the page in headless Chromium:
its first view is the first mapping camera's photo."""
from __future__ import annotations

import math

import numpy as np
import pytest

viser = pytest.importorskip("viser", reason="the viewer extra is not installed (pip install 'gsplatloc[viewer]')")

from gsplatloc.geometry import camera_center, rotmat_to_quat  # noqa: E402
from gsplatloc.viewer.app import Viewer  # noqa: E402
from gsplatloc.viewer.records import FAILED_COLOR, GT_COLOR  # noqa: E402
from gsplatloc.viewer.splats import select_splats, size_mask  # noqa: E402
from headless_chromium import (  # noqa: E402
    BROWSERS, Chromium, find_chromium, grey_ncc, wait_for_screenshot, wait_rendered,
)

# the first view against the first mapping image (grey NCC at 64x48): ~0.9 from the first
# mapping camera, below 0 for an overview of the whole map
MIN_FIRST_VIEW_NCC = 0.5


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
    largest = np.exp(gmap.log_scales.numpy()[expected].max(1))
    expected = expected[largest <= np.percentile(largest, 98.0)]  # the largest 2 % hidden by default
    assert handle.buffer.shape == (len(expected), 8)  # viser's packed splats, one row each
    np.testing.assert_allclose(handle.centers, gmap.means.numpy()[expected], atol=1e-6)
    assert viewer.splats.num_total == len(gmap)
    viewer.panel.size_slider.value = 100.0  # the GUI's size limit: all
    assert handle.buffer.shape[0] == len(viewer.splats)
    viewer.set_max_splat_size(90.0)
    assert handle.buffer.shape[0] == int(size_mask(viewer.splats.max_scales, 90.0).sum()) < 0.91 * len(viewer.splats)
    viewer.set_max_splat_size(98.0)
    assert viewer.panel.size_slider.value == 98.0 and handle.buffer.shape[0] == len(expected)
    # descriptor colouring through the GUI checkbox, and back
    rgb_before = handle.rgbs.copy()
    viewer.panel.feature_box.value = True
    features = viewer.splats.feature_rgbs[viewer.visible_mask()]
    assert np.abs(handle.rgbs.astype(int) - (features * 255).round().astype(int)).max() <= 1
    assert not np.array_equal(handle.rgbs, rgb_before)
    viewer.set_feature_colors(False)
    assert np.array_equal(handle.rgbs, rgb_before)


def test_level_of_detail(room_map):
    gmap = room_map[0]
    with Viewer(gmap, port=0, max_splats=500, max_splat_size=100.0) as v:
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
        assert h[k].image is None  # thumbnails are off by default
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


def test_thumbnails(viewer, room_scene):
    h = viewer.handles
    names = [k for k in h if k.startswith(("/cameras/mapping/", "/queries/gt/"))]
    assert len(names) == len(room_scene.mapping) + len(room_scene.queries)
    viewer.panel.thumb_box.value = True  # the GUI checkbox
    assert all(h[k].image is not None and max(h[k].image.shape[:2]) == viewer.thumb_side for k in names)
    viewer.set_thumbnails(False)
    assert all(h[k].image is None for k in names) and not viewer.panel.thumb_box.value


def test_first_view_is_the_first_mapping_camera(viewer, room_scene, room_map):
    f = room_scene.mapping[0]
    view, cam = viewer.first_view, viewer.server.initial_camera
    np.testing.assert_allclose(cam.position, f.center, atol=1e-6)
    direction = (cam.look_at - cam.position) / np.linalg.norm(cam.look_at - cam.position)
    np.testing.assert_allclose(direction, f.R[2], atol=1e-6)  # OpenCV z: forward
    np.testing.assert_allclose(cam.up, -f.R[1], atol=1e-6)  # OpenCV y: down
    assert math.isclose(cam.fov, 2 * math.atan2(f.camera.height / 2, f.K[1, 1]), rel_tol=1e-9)
    assert np.linalg.norm(view.look_at - view.position) > 0.1 * viewer.frame.extent  # orbits the scene, not the eye
    with Viewer(room_map[0], port=0) as v:  # no scene: the map's centre
        np.testing.assert_allclose(v.server.initial_camera.look_at, v.frame.center, atol=1e-6)


@pytest.mark.slow
@pytest.mark.skipif(find_chromium() is None, reason=f"no headless browser on PATH (tried {', '.join(BROWSERS)}; "
                                                    "Debian: apt-get install chromium)")
def test_first_view_in_chromium(viewer, room_scene, tmp_path):
    """The page draws, and its first view looks like the first mapping image."""
    width, height = 800, 600  # the room's 4:3 aspect: the screenshot frames what the photo frames
    with Chromium(width, height) as browser:
        browser.goto(viewer.url)
        assert browser.wait_for_text("Gaussians shown", timeout=60), browser.console[-5:]
        assert len(viewer.server.get_clients()) >= 1
        viewer.server.gui.main_panel.minimize()  # the panel and the notices off the canvas
        browser.hide_notifications()
        png, std = wait_rendered(browser, min_std=10.0, timeout=60)
        assert std >= 10.0, f"the canvas looks blank (grey-level std {std:.1f}); screenshot in {tmp_path}"
        photo = room_scene.mapping[0].load_image()
        # until the splats' depth sort has settled (no fixed wait: a slow machine takes longer)
        png = wait_for_screenshot(browser, lambda p: grey_ncc(p, photo) >= MIN_FIRST_VIEW_NCC)
        (tmp_path / "first_view.png").write_bytes(png)
    ncc = grey_ncc(png, photo)
    assert ncc >= MIN_FIRST_VIEW_NCC, f"first view vs first mapping image: NCC {ncc:.3f}; screenshot in {tmp_path}"
