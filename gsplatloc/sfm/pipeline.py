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
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Sequence, get_args

import cv2
import numpy as np

from ..errors import SceneError
from ..geometry import orthonormalize
from ..data.scene import Frame
from ..data.imageio import image_header, read_image
from ..data.readers.common import UNDISTORT_MODES, UndistortMode, check_choice, reconstruction_points
from ..data.writer import write_canonical_scene
from ..util import to_jsonable, write_json
from .align import aligned_pose_errors, similarity_align
from .pairs import (IMAGE_EXTENSIONS, MATCHERS, SEQUENTIAL_MIN_IMAGES, Matcher, choose_matcher,
                    is_numbered_sequence, list_images, sequential_pairs)
from .reconstruct import MIN_IMAGES, listed, mapping_only_points, reconstruct
from .report import SfmReport

SFM_VERSION = 1
CameraMode = Literal["auto", "single", "per_image"]
CAMERA_MODES: tuple[str, ...] = get_args(CameraMode)

__all__ = [
    "SfmReport", "run_sfm", "list_images", "is_numbered_sequence", "choose_matcher", "sequential_pairs",
    "similarity_align", "aligned_pose_errors", "IMAGE_EXTENSIONS", "MATCHERS", "Matcher", "CAMERA_MODES",
    "CameraMode", "MIN_IMAGES", "SEQUENTIAL_MIN_IMAGES", "default_work_dir", "file_stamp",
]


class _Say:
    def __init__(self, enabled: bool):
        self.enabled = enabled

    def __call__(self, msg: str) -> None:
        if self.enabled:
            print(f"sfm: {msg}", flush=True)


def default_work_dir(out: Path) -> Path:
    """``<out>/../.<out name>.sfm-work``: the work folder when none is given."""
    out = Path(out)
    return out.parent / f".{out.name}.sfm-work"


def file_stamp(path: Path) -> list:
    """[name, size, mtime_ns] of a file: what the caches compare."""
    st = path.stat()
    return [path.name, int(st.st_size), int(st.st_mtime_ns)]


def _image_info(path: Path) -> Optional[tuple[int, int, tuple]]:
    """(width, height, (make, model, focal)) from the file header, None if unreadable."""
    from PIL import Image

    try:
        hdr = image_header(path)
        w, h = hdr.width, hdr.height
        make, model = hdr.make_model
        try:
            focal = f"{float(hdr.tags[37386]):.3f}" if 37386 in hdr.tags else ""
        except (TypeError, ValueError, ZeroDivisionError):
            focal = ""
        with Image.open(path) as im:
            im.verify()  # PNG: chunk CRCs; a truncated JPEG passes here and is caught after extraction
        return int(w), int(h), (make, model, focal)
    except Exception:
        return None


# --------------------------------------------------------------------------- the pipeline


@dataclass
class _Job:
    """One :func:`run_sfm` call: its arguments, the work folder and what the stages share."""

    pycolmap: object
    src: Path
    out: Path
    work: Path
    say: _Say
    query_every: Optional[int]
    queries: Optional[Sequence[str]]
    matcher: str
    max_side: Optional[int]
    progress: bool
    fps: float
    blur_threshold: float
    max_features: int
    camera_model: str
    camera_mode: str
    overlap: int
    loop_keyframes: int
    num_threads: int
    seed: int
    undistort: str
    overwrite: bool
    name: Optional[str]
    t_start: float = field(default_factory=time.time)
    stage: dict = field(default_factory=dict)  # stage name -> seconds

    @property
    def db_path(self) -> Path:
        return self.work / "database.db"

    @property
    def model_path(self) -> Path:
        return self.work / "model"


@dataclass
class _Images:
    """The images SfM runs on: ``folder`` (the input, or the frames cut from a video)."""

    folder: Path
    from_video: bool = False
    frames_from_video: int = 0
    skipped_blurry: list[int] = field(default_factory=list)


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
    job = _Job(pycolmap, src, out, work, _Say(progress), query_every=query_every, queries=queries, matcher=matcher,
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
            _clean_work(work, created)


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


def _run(job: _Job) -> SfmReport:
    """Steps 1-7 of the module docstring, in the prepared work folder."""
    images = _input_images(job)
    names, infos, unreadable = _readable_images(job, images.folder)
    kind, reason = choose_matcher(names, job.matcher, images.from_video)
    options = {"max_side": job.max_side, "max_features": int(job.max_features), "camera_model": job.camera_model,
               "camera_mode": job.camera_mode, "matcher": kind, "overlap": int(job.overlap),
               "loop_keyframes": int(job.loop_keyframes), "seed": int(job.seed)}
    key = {"version": SFM_VERSION, "pycolmap": job.pycolmap.__version__, "options": options,
           "images": [file_stamp(images.folder / n) for n in names]}
    reused = (job.model_path.is_dir() and job.db_path.is_file() and _read_json(job.work / "sfm_key.json") == key)
    sfm_dir = _sfm_images(job, images.folder, names, infos, reused)
    groups = _camera_groups(names, infos, job.camera_mode)
    sizes = sorted({infos[n][:2] for n in names})
    job.say(f"{len(names)} images in {images.folder} ({', '.join(f'{w}x{h}' for w, h in sizes[:4])}"
            f"{' ...' if len(sizes) > 4 else ''}; {len(groups)} camera(s) {job.camera_model}), "
            f"{kind} matching ({reason})")
    rec, meta = _sfm_model(job, reused, key, sfm_dir, names, groups, kind, options)
    reg_ids, qset, unregistered = _query_split(job, rec, names)
    mean_err = float(rec.compute_mean_reprojection_error())
    points, colors = _scene_points(job, rec, qset, sfm_dir, options, len(reg_ids))
    if unregistered:
        job.say(f"{len(unregistered)} image(s) not registered (listed in scene.json): {listed(unregistered, 20)}")
    t = time.time()
    mapping, query_frames, cam_report = _scene_frames(rec, reg_ids, qset, sfm_dir, job.undistort)
    report = SfmReport(
        out=job.out, num_images=len(names), num_registered=len(reg_ids), unregistered=unregistered,
        num_points=len(points), num_points_sfm=int(rec.num_points3D()), mean_reprojection_error=mean_err,
        time_s=0.0, matcher=kind, matcher_reason=reason, num_models=int(meta.get("num_models", 1)),
        queries=sorted(qset), unreadable=unreadable, cameras=cam_report, stage_times=job.stage,
        num_pairs=int(meta.get("num_pairs", 0)), num_verified_pairs=int(meta.get("num_verified_pairs", 0)),
        reused=bool(reused), frames_from_video=images.frames_from_video, skipped_blurry=images.skipped_blurry,
    )
    _write_scene(job, report, images, mapping, query_frames, points, colors, options, key, bool(qset), t)
    return report


def _input_images(job: _Job) -> _Images:
    """Step 1: the image folder, or for a video the sharp frames cut from it (reused from
    ``work/frames`` when extracted from the same video with the same options)."""
    src = job.src
    if not src.is_file():
        return _Images(src)
    from .video import extract_frames, is_video

    if not is_video(src):
        raise SceneError(f"{src}: not a folder of images or a video file "
                         f"(video extensions: .mp4 .mov .avi .mkv ...)")
    t = time.time()
    vkey = {"video": file_stamp(src), "fps": job.fps, "blur_threshold": job.blur_threshold}
    frames_dir = job.work / "frames"
    vkey_path = job.work / "frames_key.json"
    if frames_dir.is_dir() and vkey_path.is_file() and _read_json(vkey_path) == vkey:
        job.say(f"video: reusing {len(list_images(frames_dir))} extracted frames in {frames_dir}")
    else:
        shutil.rmtree(frames_dir, ignore_errors=True)
        vkey_path.unlink(missing_ok=True)
        extract_frames(src, frames_dir, fps=job.fps, blur_threshold=job.blur_threshold, progress=job.progress)
        write_json(vkey, vkey_path, indent=None)
    job.stage["frames"] = time.time() - t
    return _Images(frames_dir, True, len(list_images(frames_dir)), _read_skipped(frames_dir / "skipped_frames.txt"))


def _readable_images(job: _Job, img_dir: Path) -> tuple[list[str], dict, list[str]]:
    """(readable image names, name -> (width, height, EXIF camera), unreadable names);
    fewer than MIN_IMAGES images (readable or not) is a SceneError."""
    names = list_images(img_dir)
    if len(names) < MIN_IMAGES:
        raise SceneError(f"{job.src}: {len(names)} image(s); structure from motion needs at least "
                         f"{MIN_IMAGES} overlapping photos")
    infos = {n: _image_info(img_dir / n) for n in names}
    unreadable = [n for n in names if infos[n] is None]
    names = [n for n in names if infos[n] is not None]
    if unreadable:
        job.say(f"{len(unreadable)} unreadable image(s) left out: {listed(unreadable)}")
    if len(names) < MIN_IMAGES:
        raise SceneError(f"{job.src}: {len(names)} readable image(s); structure from motion needs at least "
                         f"{MIN_IMAGES} overlapping photos")
    return names, infos, unreadable


def _sfm_images(job: _Job, img_dir: Path, names: list[str], infos: dict, reused: bool) -> Path:
    """The folder SfM reads: ``img_dir``, or ``work/images`` with upright copies, resized
    to ``max_side``, when an image is larger or stored sideways with an EXIF orientation
    tag (made again unless the model is reused). SfM, the written scene and every later
    read then see the same upright pixels (docs/conventions.md)."""
    max_side = job.max_side
    too_large = bool(max_side) and any(max(infos[n][:2]) > max_side for n in names)
    if not too_large and not any(image_header(img_dir / n).orientation != 1 for n in names):
        return img_dir
    sfm_dir = job.work / "images"
    if not reused or not sfm_dir.is_dir():
        t = time.time()
        shutil.rmtree(sfm_dir, ignore_errors=True)
        sfm_dir.mkdir(parents=True)
        for n in names:
            _resize_copy(img_dir / n, sfm_dir / n, max_side)
        job.stage["resize"] = time.time() - t
    return sfm_dir


def _sfm_model(job: _Job, reused: bool, key: dict, sfm_dir: Path, names, groups, kind: str, options: dict):
    """Steps 2-4 -> (Reconstruction, info dict): read back from the work folder when
    ``reused``, else run and stored there with ``sfm_key.json``."""
    pycolmap, work = job.pycolmap, job.work
    if reused:
        job.say(f"reusing the SfM model in {work} (same images and options)")
        job.stage.update({k: 0.0 for k in ("features", "matching", "mapping")})
        return pycolmap.Reconstruction(str(job.model_path)), _read_json(work / "sfm_info.json") or {}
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


def _query_split(job: _Job, rec, names: list[str]) -> tuple[list[int], set[str], list[str]]:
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


def _scene_points(job: _Job, rec, qset: set[str], sfm_dir: Path, options: dict,
                  num_registered: int) -> tuple[np.ndarray, np.ndarray]:
    """Step 5's points: xyz [P,3] float64, rgb [P,3] uint8 of the SfM model, or with
    queries, re-triangulated from the mapping images only."""
    t = time.time()
    point_rec = rec
    if qset:
        point_rec = mapping_only_points(job.pycolmap, rec, qset, job.db_path, sfm_dir, job.work, options,
                                        job.num_threads)
        job.say(f"queries: {len(qset)} of {num_registered} registered images"
                + (f" (every {job.query_every}-th)" if job.queries is None else " (listed)")
                + f"; points3D re-triangulated from the {num_registered - len(qset)} mapping images: "
                f"{point_rec.num_points3D()} points (SfM model: {rec.num_points3D()}), {time.time() - t:.1f} s")
    job.stage["queries"] = time.time() - t
    return reconstruction_points(point_rec)


def _scene_frames(rec, reg_ids: list[int], qset: set[str], sfm_dir: Path,
                  undistort: str) -> tuple[list[Frame], list[Frame], list[dict]]:
    """Step 6: (mapping frames, query frames, both sorted by name; camera report), each
    frame with its PINHOLE camera and the Distortion the writer removes."""
    from ..data.readers.colmap import camera_to_pinhole

    cams, cam_report = {}, []
    for cid, c in rec.cameras.items():
        cams[cid] = camera_to_pinhole(c.model.name, c.width, c.height, c.params, undistort,
                                      where=f"SfM camera {cid}")
        native = cams[cid][0]
        cam_report.append({"camera_id": int(cid), "model": c.model.name, "width": int(c.width),
                           "height": int(c.height), "params": [float(v) for v in c.params],
                           "pinhole": [native.fx, native.fy, native.cx, native.cy],
                           "images": sum(1 for i in reg_ids if rec.image(i).camera_id == cid)})
    mapping, query_frames = [], []
    for i in reg_ids:
        im = rec.image(i)
        pose = im.cam_from_world()
        native, dist = cams[im.camera_id]
        fr = Frame(name=im.name, image_path=sfm_dir / im.name, camera=native,
                   R=orthonormalize(np.asarray(pose.rotation.matrix(), np.float64)),
                   t=np.asarray(pose.translation, np.float64), native=native, distortion=dist)
        (query_frames if im.name in qset else mapping).append(fr)
    mapping.sort(key=lambda f: f.name)
    query_frames.sort(key=lambda f: f.name)
    return mapping, query_frames, cam_report


def _write_scene(job: _Job, report: SfmReport, images: _Images, mapping, query_frames, points, colors,
                 options: dict, key: dict, has_queries: bool, t: float) -> None:
    """Step 7: the canonical scene with the report in ``scene.json["sfm"]`` (final times
    patched in after writing); ``t``: when step 6 started."""
    scene_meta = {
        "name": job.name or (job.src.stem if images.from_video else job.src.resolve().name),
        "units": "sfm",
        "source": str(job.src.resolve()),
        "sfm": {
            **report.to_dict(),
            "tool": f"pycolmap {job.pycolmap.__version__} (SIFT, incremental mapping)",
            "options": options,
            "points3D": ("re-triangulated from mapping images only (query frames de-registered, poses fixed)"
                         if has_queries else "the SfM model's points (no queries)"),
            "undistortion": f"{job.undistort}: {job.camera_model} -> PINHOLE, same image size",
            "query_every": job.query_every,
            "cache_key": key,
        },
    }
    scene_meta["sfm"].pop("out", None)
    write_canonical_scene(job.out, mapping, query_frames, points, colors, meta=scene_meta, overwrite=job.overwrite)
    job.stage["write"] = time.time() - t
    report.time_s = time.time() - job.t_start
    _patch_scene_json(job.out, {"time_s": report.time_s, "stage_times": job.stage})  # final times
    job.say(f"scene: {len(mapping)} mapping + {len(query_frames)} query images (PINHOLE, undistorted), "
            f"{len(points)} points -> {job.out}, {job.stage['write']:.1f} s")
    job.say(report.summary()[len("sfm: "):])


# --------------------------------------------------------------------------- work folder and files


_WORK_ENTRIES = ("database.db", "model", "sparse", "triangulated", "images", "frames", "pairs.txt",
                 "sfm_key.json", "sfm_info.json", "frames_key.json")


def _clean_work(work: Path, created: bool) -> None:
    """Remove the work folder if this run made it, else only what SfM writes there."""
    if created:
        shutil.rmtree(work, ignore_errors=True)
        return
    for n in _WORK_ENTRIES:
        p = work / n
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _read_skipped(path: Path) -> list[int]:
    """Frame indices listed in a video's ``skipped_frames.txt`` ([] when absent)."""
    out = []
    if path.is_file():
        for line in path.read_text().splitlines():
            tok = line.split()
            if tok and tok[0].isdigit():
                out.append(int(tok[0]))
    return out


def _read_json(path: Path):
    """The JSON value in ``path``, None when missing or malformed."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _patch_scene_json(out: Path, sfm_updates: dict) -> None:
    sj = out / "scene.json"
    meta = _read_json(sj) or {}
    meta.setdefault("sfm", {}).update(to_jsonable(sfm_updates))
    write_json(meta, sj)


def _resize_copy(src: Path, dst: Path, max_side: Optional[int]) -> None:
    """``src`` upright (EXIF orientation applied, :func:`read_image`) and resized so its
    longer side is at most ``max_side``, written to ``dst`` without an orientation tag
    (JPEG quality 95)."""
    img = read_image(src)
    h, w = img.shape[:2]
    s = max_side / max(h, w) if max_side else 1.0
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if dst.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(dst), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params):
        raise SceneError(f"{dst}: could not write the resized image")


def _camera_groups(names: list[str], infos: dict, camera_mode: str) -> list[list[str]]:
    """Image names grouped into SfM cameras: all in one ("single"), one each
    ("per_image"), or by (width, height, EXIF camera) ("auto")."""
    if camera_mode == "single":
        return [list(names)]
    if camera_mode == "per_image":
        return [[n] for n in names]
    groups: dict = {}
    for n in names:
        w, h, exif = infos[n]
        groups.setdefault((w, h, exif), []).append(n)
    return list(groups.values())
