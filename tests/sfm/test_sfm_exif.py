"""Photo folders as phones write them: pixels stored sideways with an EXIF orientation
tag. Structure from motion, the written scene and every later read see the upright
image, so poses and intrinsics refer to the photo as it is displayed."""
from __future__ import annotations

import numpy as np
from PIL import Image

from gsplatloc.data import load_scene
from gsplatloc.sfm.align import aligned_pose_errors
from gsplatloc.sfm.pipeline import run_sfm
from gsplatloc.synthetic import render_view
from test_sfm import FEATURES, corner_views


def _save_sideways(path, rgb: np.ndarray, orientation: int) -> None:
    """Store ``rgb`` so that a viewer applying the EXIF tag shows it upright."""
    stored = {6: np.rot90(rgb, 1), 8: np.rot90(rgb, -1), 3: np.rot90(rgb, 2)}[orientation]
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(np.ascontiguousarray(stored)).save(path, quality=95, exif=exif.tobytes())


def test_sfm_on_exif_rotated_photos(tmp_path):
    room, cam, poses = corner_views()
    photos = tmp_path / "photos"
    photos.mkdir()
    truth = {}
    for i, (R, t) in enumerate(poses):
        rgb, _ = render_view(room, R, t, cam)
        name = f"view_{i:02d}.jpg"
        if i % 3 == 0:
            Image.fromarray(rgb).save(photos / name, quality=95)  # plain upright JPEG
        else:
            _save_sideways(photos / name, rgb, 6 if i % 3 == 1 else 8)
        truth[name] = (R, t)
    out = tmp_path / "scene"
    report = run_sfm(photos, out, max_features=FEATURES)
    assert report.num_registered == len(poses), report.unregistered
    scene = load_scene(out)
    for f in scene.frames:  # upright intrinsics and images, whatever the file stored
        assert (f.camera.width, f.camera.height) == (cam.width, cam.height)
        assert f.load_image().shape == (cam.height, cam.width, 3)
        assert abs(f.camera.fx / cam.fx - 1) < 0.02
    err = aligned_pose_errors({f.name: (f.R, f.t) for f in scene.frames}, truth)
    assert err["median_center_error_pct"] < 1.0 and err["max_rotation_deg"] < 1.0, err
