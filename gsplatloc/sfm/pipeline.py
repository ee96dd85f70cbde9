"""Structure from motion with pycolmap: a canonical scene from plain photos or a video.

``gsplatloc sfm PHOTOS_DIR|VIDEO --out SCENE`` and the ``images`` scene format (a folder
holding only photos, see :mod:`gsplatloc.data.readers.photos`) both call :func:`run_sfm`:

1. **Images.** Every image file directly in the folder (sorted names). A video is first
   cut into sharp frames (:func:`gsplatloc.sfm.video.extract_frames`). Unreadable
   files are listed and left out; ``max_side`` resizes the images (into the work
   folder) before anything else, and the scene keeps that size. Images are grouped
   into cameras by (width, height, EXIF make / model / focal length): one shared
   ``SIMPLE_RADIAL`` camera per group (COLMAP's default model), so a phone video or a
   photo set from one camera shares one calibration.
2. **Features.** SIFT (pycolmap, CPU or CUDA when pycolmap has it), ``max_features``
   per image.
3. **Matching.** ``exhaustive`` (every pair) or ``sequential`` (each image with its
   ``overlap`` successors, with quadratic look-ahead i+2^k, plus *loop pairs*: every
   pair of ~``loop_keyframes`` evenly spaced key frames, so that a path returning to
   its start is matched without a vocabulary tree, which this offline package does not
   ship). ``auto`` (default) picks sequential for a video, and for more than
   :data:`SEQUENTIAL_MIN_IMAGES` images whose names form a numbered sequence
   (``IMG_0012.jpg``, ``frame_000120.jpg``, ``0001.png``: one common prefix / suffix and
   a number); exhaustive otherwise (always for small sets, where it is cheap and the
   most robust).
4. **Mapping.** pycolmap's incremental mapper (minimum model size 3); the largest model
   (most registered images) is kept. Images outside it are *unregistered*: printed and
   stored in ``scene.json`` (``sfm.unregistered``), never dropped silently.
5. **Queries.** ``query_every=K`` makes every K-th registered image (sorted names,
   starting with the first, as the colmap reader's ``test_every``) a query, or
   ``queries`` names them. Their poses stay in ``images.txt`` (ground truth for
   evaluation), but points3D must come from mapping images only: the query frames are
   de-registered from a copy of the model and **all points are re-triangulated** from
   the mapping images' verified matches with the poses held fixed
   (``pycolmap.triangulate_points``: track creation, completion, merging and a
   point-only bundle adjustment). So no query observation enters any track, and point
   positions are not refined with query observations either (the query poses did take
   part in the SfM bundle adjustment, as in any SfM-derived ground truth).
6. **Undistortion** (our own path, not ``pycolmap.undistort_images``): the SfM camera
   (SIMPLE_RADIAL) becomes a :class:`~gsplatloc.data.scene.Distortion` and a PINHOLE
   camera of the same size with the widest view that has no black border
   (:func:`~gsplatloc.data.scene.undistorted_camera`, ``crop``), exactly what the colmap
   reader does at load for a distorted model; the writer then stores undistorted
   images. Poses and points are unchanged by this (same centre and axes). One code path
   for every distorted input, and the image size stays what the user gave.
7. **Output**: :func:`~gsplatloc.data.writer.write_canonical_scene` (docs/formats.md)
   with the SfM report in ``scene.json["sfm"]``. Units are arbitrary (SfM
   scale): ``"units": "sfm"``.

A folder with fewer than 3 images, images with no verified match, or a largest model
of fewer than 3 images is a one-line :class:`~gsplatloc.errors.SceneError`.

The work folder (database, raw model) is ``work_dir`` or ``<out>/../.<out name>.sfm-work``;
it is deleted after a successful run unless ``keep_work``. When it already holds a model
made from the same images with the same options (``sfm_key.json``), steps 2-4 are
reused and only the query split, re-triangulation and writing run again.

Modules: step 1 :mod:`.images` (and :mod:`.video`), steps 2-4 :mod:`.reconstruct` (pairs
in :mod:`.pairs`), the query split here, points, frames and the written scene
:mod:`.output`, the work folder :mod:`.workdir`.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Literal, Optional, Sequence, get_args

from ..data.readers.common import UNDISTORT_MODES, UndistortMode, check_choice
from ..errors import SceneError
from ..util import file_stamp, write_json
from .images import camera_groups, input_images, readable_images, sfm_images
from .job import Say, SfmJob
from .output import scene_frames, scene_points, write_scene
from .pairs import MATCHERS, Matcher, choose_matcher
from .reconstruct import listed, reconstruct
from .report import SfmReport
from .workdir import clean_work, default_work_dir, read_json

SFM_VERSION = 1  # part of the work folder's cache key: bump when a stage changes its output
CameraMode = Literal["auto", "single", "per_image"]
CAMERA_MODES: tuple[str, ...] = get_args(CameraMode)

__all__ = ["CAMERA_MODES", "CameraMode", "SfmReport", "run_sfm"]


def run_sfm(
    images_dir,
    out,
    query_every: Optional[int] = None,
    matcher: Matcher = "auto",
    max_side: Optional[int] = None,
    progress: bool = True,
    *,
    queries: Optional[Sequence[str]] = None,
    fps: float = 2.0,
    blur_threshold: float = 0.5,
    max_features: int = 8192,
    camera_model: str = "SIMPLE_RADIAL",
    camera_mode: CameraMode = "auto",
    overlap: int = 10,
    loop_keyframes: int = 30,
    num_threads: int = -1,
    seed: int = 0,
    undistort: UndistortMode = "crop",
    work_dir=None,
    keep_work: bool = False,
    overwrite: bool = False,
    name: Optional[str] = None,
) -> SfmReport:
    """Structure from motion on a folder of images (or a video file) -> canonical scene.

    images_dir: a folder of images, or a video file (frames extracted at ``fps``, blurry
        slots skipped, see :mod:`gsplatloc.sfm.video`).
    out: the canonical scene folder to write (must not exist unless ``overwrite``).
    query_every: every K-th registered image (sorted names) is a query; ``queries``
        names them instead (names not registered are reported and ignored).
    matcher: "auto", "exhaustive" or "sequential" (see the module docstring).
    max_side: resize the images so the longer side is at most this before SfM.
    camera_mode: "auto" (one camera per (size, EXIF camera) group), "single" or "per_image".
    undistort: "crop" or "keep" (:func:`~gsplatloc.data.scene.undistorted_camera`).
    work_dir: database and raw model (default ``<out>/../.<out name>.sfm-work``), reused
        when it holds a model of the same images and options.
    Returns an :class:`SfmReport`; the same report is in ``out/scene.json["sfm"]``.
    """
    import pycolmap

    src, out = Path(images_dir), Path(out)
    _check_arguments(src, out, overwrite, query_every, max_side, matcher, camera_mode, undistort)
    work = Path(work_dir) if work_dir is not None else default_work_dir(out)
    created = not work.exists()
    work.mkdir(parents=True, exist_ok=True)
    job = SfmJob(pycolmap, src, out, work, Say(progress), query_every=query_every, queries=queries, matcher=matcher,
                 max_side=max_side, progress=progress, fps=fps, blur_threshold=blur_threshold,
                 max_features=max_features, camera_model=camera_model, camera_mode=camera_mode, overlap=overlap,
                 loop_keyframes=loop_keyframes, num_threads=num_threads, seed=seed, undistort=undistort,
                 overwrite=overwrite, name=name)
    ok = False
    try:
        report = _run(job)
        ok = True
        return report
    finally:
        if not keep_work and (ok or work_dir is None):
            clean_work(work, created)


def _check_arguments(src: Path, out: Path, overwrite: bool, query_every, max_side, matcher: str, camera_mode: str,
                     undistort: str) -> None:
    """One-line SceneError for an argument :func:`run_sfm` cannot use."""
    if out.exists() and not overwrite:
        raise SceneError(f"{out}: already exists (choose another --out or remove it)")
    if query_every is not None and (isinstance(query_every, bool) or int(query_every) < 1):
        raise SceneError(f"--query-every must be a positive integer, got {query_every!r}")
    if max_side is not None and int(max_side) < 16:
        raise SceneError(f"--max-side must be at least 16 pixels, got {max_side}")
    check_choice("camera_mode", camera_mode, CAMERA_MODES)
    check_choice("matcher", matcher, MATCHERS)
    check_choice("undistort", undistort, UNDISTORT_MODES)
    if not src.exists():
        raise SceneError(f"{src}: no such folder or video")


def _run(job: SfmJob) -> SfmReport:
    """Steps 1-7 of the module docstring, in the prepared work folder."""
    images = input_images(job)
    names, infos, unreadable = readable_images(job, images.folder)
    kind, reason = choose_matcher(names, job.matcher, images.from_video)
    options = {"max_side": job.max_side, "max_features": int(job.max_features), "camera_model": job.camera_model,
               "camera_mode": job.camera_mode, "matcher": kind, "overlap": int(job.overlap),
               "loop_keyframes": int(job.loop_keyframes), "seed": int(job.seed)}
    key = {"version": SFM_VERSION, "pycolmap": job.pycolmap.__version__, "options": options,
           "images": [file_stamp(images.folder / n) for n in names]}
    reused = (job.model_path.is_dir() and job.db_path.is_file() and read_json(job.work / "sfm_key.json") == key)
    sfm_dir = sfm_images(job, images.folder, names, infos, reused)
    groups = camera_groups(names, infos, job.camera_mode)
    sizes = sorted({infos[n][:2] for n in names})
    job.say(f"{len(names)} images in {images.folder} ({', '.join(f'{w}x{h}' for w, h in sizes[:4])}"
            f"{' ...' if len(sizes) > 4 else ''}; {len(groups)} camera(s) {job.camera_model}), "
            f"{kind} matching ({reason})")
    rec, meta = _sfm_model(job, reused, key, sfm_dir, names, groups, kind, options)
    reg_ids, qset, unregistered = _query_split(job, rec, names)
    mean_err = float(rec.compute_mean_reprojection_error())
    points, colors = scene_points(job, rec, qset, sfm_dir, options, len(reg_ids))
    if unregistered:
        job.say(f"{len(unregistered)} image(s) not registered (listed in scene.json): {listed(unregistered, 20)}")
    t = time.time()
    mapping, query_frames, cam_report = scene_frames(rec, reg_ids, qset, sfm_dir, job.undistort)
    report = SfmReport(
        out=job.out, num_images=len(names), num_registered=len(reg_ids), unregistered=unregistered,
        num_points=len(points), num_points_sfm=int(rec.num_points3D()), mean_reprojection_error=mean_err,
        time_s=0.0, matcher=kind, matcher_reason=reason, num_models=int(meta.get("num_models", 1)),
        queries=sorted(qset), unreadable=unreadable, cameras=cam_report, stage_times=job.stage,
        num_pairs=int(meta.get("num_pairs", 0)), num_verified_pairs=int(meta.get("num_verified_pairs", 0)),
        reused=bool(reused), frames_from_video=images.frames_from_video, skipped_blurry=images.skipped_blurry,
    )
    write_scene(job, report, images, mapping, query_frames, points, colors, options, key, bool(qset), t)
    return report


def _sfm_model(job: SfmJob, reused: bool, key: dict, sfm_dir: Path, names, groups, kind: str, options: dict):
    """Steps 2-4 -> (Reconstruction, info dict): read back from the work folder when
    ``reused``, else run and stored there with ``sfm_key.json``."""
    pycolmap, work = job.pycolmap, job.work
    if reused:
        job.say(f"reusing the SfM model in {work} (same images and options)")
        job.stage.update({k: 0.0 for k in ("features", "matching", "mapping")})
        return pycolmap.Reconstruction(str(job.model_path)), read_json(work / "sfm_info.json") or {}
    for p in (work / "sfm_key.json", work / "sfm_info.json"):
        p.unlink(missing_ok=True)
    shutil.rmtree(job.model_path, ignore_errors=True)
    job.db_path.unlink(missing_ok=True)
    rec, meta = reconstruct(pycolmap, sfm_dir, names, groups, job.db_path, work, kind, options,
                            job.num_threads, job.say, job.stage)
    job.model_path.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(job.model_path))
    write_json(meta, work / "sfm_info.json", indent=None)
    write_json(key, work / "sfm_key.json", indent=None)
    return rec, meta


def _query_split(job: SfmJob, rec, names: list[str]) -> tuple[list[int], set[str], list[str]]:
    """Step 5's split: (registered image ids sorted, query names, unregistered names);
    SceneError when fewer than 2 mapping images would remain."""
    reg_ids = sorted(rec.reg_image_ids())
    reg_names = sorted(rec.image(i).name for i in reg_ids)
    reg_set = set(reg_names)
    unregistered = [n for n in names if n not in reg_set]
    if job.queries is not None:
        wanted = [str(q) for q in job.queries]
        missing = [q for q in wanted if q not in reg_set]
        if missing:
            job.say(f"{len(missing)} listed query image(s) not registered, ignored: {', '.join(missing[:10])}")
        qset = set(wanted) & reg_set
    elif job.query_every:
        qset = set(reg_names[::int(job.query_every)])
    else:
        qset = set()
    if len(reg_names) - len(qset) < 2:
        raise SceneError(f"{job.src}: {len(reg_names) - len(qset)} mapping image(s) left after holding out "
                         f"{len(qset)} queries from {len(reg_names)} registered images")
    return reg_ids, qset, unregistered
