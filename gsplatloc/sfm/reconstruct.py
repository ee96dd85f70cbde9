"""The pycolmap steps of :func:`~gsplatloc.sfm.pipeline.run_sfm`: SIFT features, matching,
incremental mapping (steps 2-4 of :mod:`gsplatloc.sfm.pipeline`) and the mapping-only
re-triangulation of step 5. Every COLMAP failure becomes a one-line SceneError."""
from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path
from typing import Callable, Sequence

from ..errors import SceneError
from .pairs import sequential_pairs

MIN_IMAGES = 3

__all__ = ["MIN_IMAGES", "reconstruct", "mapping_only_points", "quiet_colmap", "listed"]


def listed(names: Sequence[str], limit: int = 10) -> str:
    """``a, b, c ...``: the first ``limit`` names, with `` ...`` when there are more."""
    return ", ".join(names[:limit]) + (" ..." if len(names) > limit else "")


@contextlib.contextmanager
def quiet_colmap(level: int = 3):
    """Silence COLMAP's glog while SfM runs (thousands of INFO lines; every failure becomes a SceneError here)."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _db_counts(pycolmap, db_path: Path, read: Callable):
    """``read(database)`` on the opened COLMAP database, closed afterwards."""
    db = pycolmap.Database.open(str(db_path))
    try:
        return read(db)
    finally:
        db.close()


def reconstruct(pycolmap, sfm_dir: Path, names, groups, db_path: Path, work: Path, kind: str, options: dict,
                num_threads: int, say, stage: dict):
    """Features, matching, incremental mapping -> (largest Reconstruction, info dict
    {"num_models", "num_pairs", "num_verified_pairs", "other_models"}).

    groups: lists of image names sharing one camera; kind: "exhaustive" | "sequential";
    stage: gets the "features", "matching", "mapping" times (s).
    """
    with quiet_colmap():
        pycolmap.set_random_seed(int(options["seed"]))
        _extract_features(pycolmap, sfm_dir, names, groups, db_path, options, num_threads, say, stage)
        num_pairs, n_verified = _match(pycolmap, sfm_dir, names, db_path, work, kind, options, num_threads, say,
                                       stage)
        t = time.time()
        mp = pycolmap.IncrementalPipelineOptions()
        mp.min_model_size = MIN_IMAGES
        mp.num_threads = int(num_threads)
        mp.random_seed = int(options["seed"])
        mp.mapper.random_seed = int(options["seed"])
        mp.triangulation.random_seed = int(options["seed"])
        recs = pycolmap.incremental_mapping(db_path, sfm_dir, work / "sparse", options=mp)
        stage["mapping"] = time.time() - t
    best, models = _largest_model(recs, sfm_dir, len(names), num_pairs, n_verified)
    say(f"mapping: {len(models)} model(s), largest {best.num_reg_images()}/{len(names)} images, "
        f"{best.num_points3D()} points, reprojection error {best.compute_mean_reprojection_error():.3f} px, "
        f"{stage['mapping']:.1f} s" + (f" (other models: {', '.join(str(m.num_reg_images()) for m in models[1:])} "
                                       "images, not kept)" if len(models) > 1 else ""))
    shutil.rmtree(work / "sparse", ignore_errors=True)
    info = {"num_models": len(models), "num_pairs": num_pairs, "num_verified_pairs": n_verified,
            "other_models": [m.num_reg_images() for m in models[1:]]}
    return best, info


def _extract_features(pycolmap, sfm_dir: Path, names, groups, db_path: Path, options: dict, num_threads: int,
                      say, stage: dict) -> None:
    """Step 2: SIFT features of every image into the database, one shared camera per group."""
    t = time.time()
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = int(num_threads)
    eo.sift.max_num_features = int(options["max_features"])
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = options["camera_model"]
    for group in groups:
        pycolmap.extract_features(db_path, sfm_dir, image_names=group, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=ro, extraction_options=eo, device=pycolmap.Device.auto)
    n_img, n_kp, in_db = _db_counts(pycolmap, db_path, lambda db: (
        db.num_images(), db.num_keypoints(),
        {im.name for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id) > 0}))
    stage["features"] = time.time() - t
    unread = [n for n in names if n not in in_db]
    if unread:
        say(f"{len(unread)} image(s) COLMAP could not read or found no features in: {listed(unread)}")
    if len(in_db) < MIN_IMAGES:
        raise SceneError(f"{sfm_dir}: features in only {len(in_db)} of {len(names)} images; structure from "
                         f"motion needs at least {MIN_IMAGES} overlapping photos")
    say(f"features: {n_kp} SIFT keypoints ({n_kp / max(n_img, 1):.0f} per image), {stage['features']:.1f} s")


def _match(pycolmap, sfm_dir: Path, names, db_path: Path, work: Path, kind: str, options: dict, num_threads: int,
           say, stage: dict) -> tuple[int, int]:
    """Step 3: exhaustive or sequential (pairs.txt) matching with geometric verification
    -> (pairs matched, pairs verified); no verified pair is a SceneError."""
    t = time.time()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = int(num_threads)
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = int(options["seed"])
    device = pycolmap.Device.auto
    if kind == "exhaustive":
        num_pairs = len(names) * (len(names) - 1) // 2
        pycolmap.match_exhaustive(db_path, matching_options=mo, verification_options=vo, device=device)
    else:
        pairs = sequential_pairs(names, options["overlap"], True, options["loop_keyframes"])
        num_pairs = len(pairs)
        pair_file = work / "pairs.txt"
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(pair_file)
        pycolmap.match_image_pairs(db_path, matching_options=mo, pairing_options=po, verification_options=vo,
                                   device=device)
    n_verified = _db_counts(pycolmap, db_path, lambda db: db.num_verified_image_pairs())
    stage["matching"] = time.time() - t
    say(f"matching ({kind}): {num_pairs} pairs, {n_verified} verified, {stage['matching']:.1f} s")
    if n_verified == 0:
        raise SceneError(f"{sfm_dir}: the images do not match each other (0 of {num_pairs} image pairs "
                         "share a verified view); SfM needs overlapping photos of one scene")
    return num_pairs, n_verified


def _largest_model(recs: dict, sfm_dir: Path, num_images: int, num_pairs: int, n_verified: int):
    """(the model with most registered images, all models largest first); SceneError
    when there is none or it has fewer than MIN_IMAGES images."""
    models = sorted(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
    if not models:
        raise SceneError(f"{sfm_dir}: structure from motion found no model: the {num_images} images do not overlap "
                         f"enough ({n_verified} of {num_pairs} pairs matched, none well enough to start a "
                         f"reconstruction of {MIN_IMAGES} images)")
    best = models[0]
    if best.num_reg_images() < MIN_IMAGES:
        raise SceneError(f"{sfm_dir}: structure from motion reconstructed only {best.num_reg_images()} of "
                         f"{num_images} images together; it needs at least {MIN_IMAGES} overlapping photos")
    return best, models


def mapping_only_points(pycolmap, rec, qset: set, db_path: Path, sfm_dir: Path, work: Path, options: dict,
                        num_threads: int):
    """The model with the query frames de-registered and every point re-triangulated
    from the mapping images (poses and intrinsics fixed)."""
    mrec = pycolmap.Reconstruction(rec)
    for i in list(mrec.reg_image_ids()):
        im = mrec.image(i)
        if im.name in qset:
            mrec.deregister_frame(im.frame_id)
    out = work / "triangulated"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(num_threads)
    opts.random_seed = int(options["seed"])
    opts.triangulation.random_seed = int(options["seed"])
    with quiet_colmap():
        tri = pycolmap.triangulate_points(mrec, str(db_path), str(sfm_dir), str(out), clear_points=True,
                                          options=opts, refine_intrinsics=False)
    qids = {rec.image(i).image_id for i in rec.reg_image_ids() if rec.image(i).name in qset}
    bad = [pid for pid, p in tri.points3D.items() if any(el.image_id in qids for el in p.track.elements)]
    if bad:  # cannot happen (the query frames are not registered); kept as a guard
        for pid in bad:
            tri.delete_point3D(pid)
    return tri
