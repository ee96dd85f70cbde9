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

import argparse
import contextlib
import dataclasses
import json
import math
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from ..errors import SceneError
from ..geometry import orthonormalize
from ..data.scene import Frame
from ..data.imageio import image_header
from ..data.writer import write_canonical_scene
from ..util import to_jsonable, write_json

SFM_VERSION = 1
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
MIN_IMAGES = 3
SEQUENTIAL_MIN_IMAGES = 40
MATCHERS = ("auto", "exhaustive", "sequential")
CAMERA_MODES = ("auto", "single", "per_image")

__all__ = [
    "SfmReport", "run_sfm", "sfm_command", "list_images", "is_numbered_sequence", "choose_matcher",
    "sequential_pairs", "similarity_align", "aligned_pose_errors", "IMAGE_EXTENSIONS",
]


# --------------------------------------------------------------------------- report


@dataclass
class SfmReport:
    """What :func:`run_sfm` did. Times in seconds, reprojection error in pixels."""

    out: Path
    num_images: int  # images given to SfM (after unreadable ones were left out)
    num_registered: int  # images in the kept model (= mapping + queries)
    unregistered: list[str]  # images not in the kept model (in a smaller model, or none)
    num_points: int  # points3D of the scene (from mapping images only when there are queries)
    num_points_sfm: int  # points of the SfM model (all registered images)
    mean_reprojection_error: float  # of the SfM model, px
    time_s: float  # the whole run
    matcher: str  # "exhaustive" or "sequential"
    matcher_reason: str
    num_models: int  # models pycolmap made (the largest is kept)
    queries: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    cameras: list[dict] = field(default_factory=list)  # SfM cameras (model, size, params, images)
    stage_times: dict = field(default_factory=dict)
    num_pairs: int = 0  # image pairs matched
    num_verified_pairs: int = 0  # pairs with a verified two-view geometry
    reused: bool = False  # steps 2-4 came from the work folder
    frames_from_video: int = 0
    skipped_blurry: list[int] = field(default_factory=list)  # video frame indices skipped as blurry

    @property
    def num_mapping(self) -> int:
        return self.num_registered - len(self.queries)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["num_mapping"] = self.num_mapping
        return to_jsonable(d)

    def summary(self) -> str:
        return (f"sfm: {self.num_registered}/{self.num_images} images registered "
                f"({self.num_mapping} mapping, {len(self.queries)} query), {self.num_points} points "
                f"({self.num_points_sfm} in the SfM model), reprojection error "
                f"{self.mean_reprojection_error:.3f} px, {self.matcher} matching, {self.time_s:.1f} s -> {self.out}")


# --------------------------------------------------------------------------- images / matcher choice


def list_images(folder: Path) -> list[str]:
    """Names of the image files directly in ``folder`` (hidden files ignored), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"{folder}: no such folder of images")
    return sorted(p.name for p in folder.iterdir()
                  if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS)


_NUMBERED = re.compile(r"^(.*?)(\d+)(\D*)$")


def _natural_key(name: str):
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def is_numbered_sequence(names: Sequence[str]) -> bool:
    """True when the names are frames of one numbered sequence: (almost) all share a
    prefix and suffix around a number (``IMG_0012.jpg``, ``frame_000120.jpg``), the
    numbers are distinct, and the gaps between consecutive numbers are regular (the
    median gap holds for at least 80 % of them)."""
    if len(names) < 3:
        return False
    parts = [_NUMBERED.match(Path(n).stem) for n in names]
    if any(p is None for p in parts):
        return False
    pattern = {}
    for p in parts:
        pattern[(p.group(1), p.group(3))] = pattern.get((p.group(1), p.group(3)), 0) + 1
    if max(pattern.values()) < 0.9 * len(names):
        return False
    nums = np.array(sorted(int(p.group(2)) for p in parts))
    gaps = np.diff(nums)
    if np.any(gaps == 0):
        return False
    med = np.median(gaps)
    return bool(np.mean(gaps <= 2 * med) >= 0.8)


def choose_matcher(names: Sequence[str], matcher: str = "auto", from_video: bool = False) -> tuple[str, str]:
    """(``exhaustive`` | ``sequential``, reason) for ``names`` (see the module docstring)."""
    if matcher not in MATCHERS:
        raise SceneError(f"unknown matcher {matcher!r} (choose from {', '.join(MATCHERS)})")
    n = len(names)
    if matcher != "auto":
        return matcher, "requested"
    if n <= SEQUENTIAL_MIN_IMAGES:
        return "exhaustive", f"{n} images <= {SEQUENTIAL_MIN_IMAGES}"
    if from_video:
        return "sequential", f"{n} video frames"
    if is_numbered_sequence(names):
        return "sequential", f"{n} images named as a numbered sequence"
    return "exhaustive", f"{n} unordered images ({n * (n - 1) // 2} pairs)"


def sequential_pairs(names: Sequence[str], overlap: int = 10, quadratic: bool = True,
                     loop_keyframes: int = 30) -> list[tuple[str, str]]:
    """Image pairs for sequential matching of ``names`` in sequence order.

    Each image with its ``overlap`` successors, with i + 2^k (k >= log2(overlap)) when
    ``quadratic``, plus every pair among ``loop_keyframes`` evenly spaced key frames
    (loop closure without a vocabulary tree). Unique pairs, each (earlier, later).
    """
    order = sorted(names, key=_natural_key)
    n = len(order)
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in range(i + 1, min(n, i + 1 + overlap)):
            pairs.add((i, j))
        if quadratic:
            k = 1
            while i + k < n:
                if k > overlap:
                    pairs.add((i, i + k))
                k *= 2
    if loop_keyframes and n > 2:
        kf = np.unique(np.linspace(0, n - 1, min(n, loop_keyframes)).round().astype(int))
        for a in range(len(kf)):
            for b in range(a + 1, len(kf)):
                pairs.add((int(kf[a]), int(kf[b])))
    return [(order[i], order[j]) for i, j in sorted(pairs)]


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


# --------------------------------------------------------------------------- similarity alignment


def similarity_align(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama): (s, R [3,3], t [3]) with dst ~ s R src + t.

    src, dst: [N,3] corresponding points, N >= 3 and not all collinear.
    """
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"similarity_align: need >= 3 point pairs, got {len(src)} and {len(dst)}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    if var <= 0:
        raise ValueError("similarity_align: the source points coincide")
    s = float(np.trace(np.diag(S) @ D) / var)
    t = md - s * R @ ms
    return s, R, t


def aligned_pose_errors(est: dict, ref: dict) -> dict:
    """Pose accuracy of ``est`` against ``ref`` after a similarity alignment (the 7-DoF
    gauge of SfM). Both map an image name to a world-to-camera (R [3,3], t [3]); the
    names they share are compared (at least 3).

    The gauge rotation is the chordal mean of R_ref^T R_est over the cameras (well
    conditioned with any camera path), then scale and translation are the least-squares
    fit of the camera centres under that rotation. (An Umeyama fit of the centres alone
    is ill-conditioned when the centres are close to a line or a flat arc, e.g. a
    walk-through: its rotation then absorbs centre noise and every camera shows the same
    spurious rotation error.)

    Returns {"names", "center_error" [N] (in ``ref`` units), "rotation_deg" [N],
    "scale", "scene_size" (largest distance between ``ref`` centres),
    "median_center_error", "median_center_error_pct" (% of scene_size),
    "median_rotation_deg", "max_center_error", "max_rotation_deg"}.
    """
    names = sorted(set(est) & set(ref))
    if len(names) < 3:
        raise ValueError(f"aligned_pose_errors: {len(names)} common images, need >= 3")
    Re = np.array([np.asarray(est[n][0], np.float64) for n in names])
    Rr = np.array([np.asarray(ref[n][0], np.float64) for n in names])
    ce = np.array([-Re[i].T @ np.asarray(est[n][1], np.float64) for i, n in enumerate(names)])
    cr = np.array([-Rr[i].T @ np.asarray(ref[n][1], np.float64) for i, n in enumerate(names)])
    # gauge rotation: X_ref = s Ra X_est + ta  =>  R_ref = R_est Ra^T  =>  Ra = R_ref^T R_est
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", Rr, Re))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    Ra = U @ D @ Vt
    a, b = ce - ce.mean(0), cr - cr.mean(0)
    denom = float((a ** 2).sum())
    s = float(np.einsum("ni,ni->", a @ Ra.T, b) / denom) if denom > 0 else 1.0
    ta = cr.mean(0) - s * Ra @ ce.mean(0)
    aligned = s * ce @ Ra.T + ta
    cerr = np.linalg.norm(aligned - cr, axis=1)
    rerr = []
    for i in range(len(names)):
        D_ = Re[i] @ Ra.T @ Rr[i].T
        w = np.array([D_[2, 1] - D_[1, 2], D_[0, 2] - D_[2, 0], D_[1, 0] - D_[0, 1]])
        rerr.append(math.degrees(math.atan2(0.5 * np.linalg.norm(w), 0.5 * (np.trace(D_) - 1.0))))  # exact near 0
    rerr = np.array(rerr)
    size = float(max(np.linalg.norm(cr[:, None] - cr[None], axis=2).max(), 1e-12))
    return {
        "names": names, "center_error": cerr, "rotation_deg": rerr, "scale": s, "scene_size": size,
        "median_center_error": float(np.median(cerr)), "median_center_error_pct": float(100 * np.median(cerr) / size),
        "median_rotation_deg": float(np.median(rerr)), "max_center_error": float(cerr.max()),
        "max_rotation_deg": float(rerr.max()),
    }


# --------------------------------------------------------------------------- the pipeline


class _Say:
    def __init__(self, enabled: bool):
        self.enabled = enabled

    def __call__(self, msg: str) -> None:
        if self.enabled:
            print(f"sfm: {msg}", flush=True)


@contextlib.contextmanager
def _quiet_colmap(level: int = 3):
    """Silence COLMAP's glog while SfM runs (thousands of INFO lines; every failure becomes a SceneError here)."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def default_work_dir(out: Path) -> Path:
    out = Path(out)
    return out.parent / f".{out.name}.sfm-work"


def file_stamp(path: Path) -> list:
    st = path.stat()
    return [path.name, int(st.st_size), int(st.st_mtime_ns)]


def run_sfm(
    images_dir,
    out,
    query_every: Optional[int] = None,
    matcher: str = "auto",
    max_side: Optional[int] = None,
    progress: bool = True,
    *,
    queries: Optional[Sequence[str]] = None,
    fps: float = 2.0,
    blur_threshold: float = 0.5,
    max_features: int = 8192,
    camera_model: str = "SIMPLE_RADIAL",
    camera_mode: str = "auto",
    overlap: int = 10,
    loop_keyframes: int = 30,
    num_threads: int = -1,
    seed: int = 0,
    undistort: str = "crop",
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
    camera_mode: "auto" (one camera per (size, EXIF camera) group), "single" or
        "per_image".
    work_dir: database and raw model (default ``<out>/../.<out name>.sfm-work``), reused
        when it holds a model of the same images and options.
    Returns an :class:`SfmReport`; the same report is in ``out/scene.json["sfm"]``.
    """
    import pycolmap

    t_start = time.time()
    say = _Say(progress)
    src = Path(images_dir)
    out = Path(out)
    if out.exists() and not overwrite:
        raise SceneError(f"{out}: already exists (choose another --out or remove it)")
    if query_every is not None and (isinstance(query_every, bool) or int(query_every) < 1):
        raise SceneError(f"--query-every must be a positive integer, got {query_every!r}")
    if max_side is not None and int(max_side) < 16:
        raise SceneError(f"--max-side must be at least 16 pixels, got {max_side}")
    if camera_mode not in CAMERA_MODES:
        raise SceneError(f"unknown camera_mode {camera_mode!r} (choose from {', '.join(CAMERA_MODES)})")
    if matcher not in MATCHERS:
        raise SceneError(f"unknown matcher {matcher!r} (choose from {', '.join(MATCHERS)})")
    if not src.exists():
        raise SceneError(f"{src}: no such folder or video")
    work = Path(work_dir) if work_dir is not None else default_work_dir(out)
    created = not work.exists()
    work.mkdir(parents=True, exist_ok=True)
    stage: dict[str, float] = {}
    ok = False
    try:
        # ---- 1. images
        from_video = src.is_file()
        frames_from_video = 0
        skipped_blurry: list[int] = []
        if from_video:
            from .video import extract_frames, is_video

            if not is_video(src):
                raise SceneError(f"{src}: not a folder of images or a video file "
                                 f"(video extensions: .mp4 .mov .avi .mkv ...)")
            t = time.time()
            vkey = {"video": file_stamp(src), "fps": fps, "blur_threshold": blur_threshold}
            frames_dir = work / "frames"
            vkey_path = work / "frames_key.json"
            if frames_dir.is_dir() and vkey_path.is_file() and json.loads(vkey_path.read_text()) == vkey:
                say(f"video: reusing {len(list_images(frames_dir))} extracted frames in {frames_dir}")
            else:
                shutil.rmtree(frames_dir, ignore_errors=True)
                vkey_path.unlink(missing_ok=True)
                extract_frames(src, frames_dir, fps=fps, blur_threshold=blur_threshold, progress=progress)
                write_json(vkey, vkey_path, indent=None)
            stage["frames"] = time.time() - t
            img_dir = frames_dir
            frames_from_video = len(list_images(frames_dir))
            skipped_blurry = _read_skipped(frames_dir / "skipped_frames.txt")
        else:
            img_dir = src
        names = list_images(img_dir)
        if len(names) < MIN_IMAGES:
            raise SceneError(f"{src}: {len(names)} image(s); structure from motion needs at least "
                             f"{MIN_IMAGES} overlapping photos")
        infos = {n: _image_info(img_dir / n) for n in names}
        unreadable = [n for n in names if infos[n] is None]
        names = [n for n in names if infos[n] is not None]
        if unreadable:
            say(f"{len(unreadable)} unreadable image(s) left out: {', '.join(unreadable[:10])}"
                + (" ..." if len(unreadable) > 10 else ""))
        if len(names) < MIN_IMAGES:
            raise SceneError(f"{src}: {len(names)} readable image(s); structure from motion needs at least "
                             f"{MIN_IMAGES} overlapping photos")
        kind, reason = choose_matcher(names, matcher, from_video)

        options = {"max_side": max_side, "max_features": int(max_features), "camera_model": camera_model,
                   "camera_mode": camera_mode, "matcher": kind, "overlap": int(overlap),
                   "loop_keyframes": int(loop_keyframes), "seed": int(seed)}
        key = {"version": SFM_VERSION, "pycolmap": pycolmap.__version__, "options": options,
               "images": [file_stamp(img_dir / n) for n in names]}
        key_path = work / "sfm_key.json"
        model_path = work / "model"
        db_path = work / "database.db"
        reused = (key_path.is_file() and model_path.is_dir() and db_path.is_file()
                  and _read_json(key_path) == key)

        # images SfM reads: the originals, or resized copies
        sfm_dir = img_dir
        if max_side and any(max(infos[n][:2]) > max_side for n in names):
            sfm_dir = work / "images"
            if not reused or not sfm_dir.is_dir():
                t = time.time()
                shutil.rmtree(sfm_dir, ignore_errors=True)
                sfm_dir.mkdir(parents=True)
                for n in names:
                    _resize_copy(img_dir / n, sfm_dir / n, int(max_side))
                stage["resize"] = time.time() - t

        groups = _camera_groups(names, infos, camera_mode)
        sizes = sorted({infos[n][:2] for n in names})
        say(f"{len(names)} images in {img_dir} ({', '.join(f'{w}x{h}' for w, h in sizes[:4])}"
            f"{' ...' if len(sizes) > 4 else ''}; {len(groups)} camera(s) {camera_model}), "
            f"{kind} matching ({reason})")

        if reused:
            say(f"reusing the SfM model in {work} (same images and options)")
            meta = _read_json(work / "sfm_info.json") or {}
            stage.update({k: 0.0 for k in ("features", "matching", "mapping")})
            rec = pycolmap.Reconstruction(str(model_path))
        else:
            for p in (key_path, work / "sfm_info.json"):
                p.unlink(missing_ok=True)
            shutil.rmtree(model_path, ignore_errors=True)
            db_path.unlink(missing_ok=True)
            rec, meta = _reconstruct(pycolmap, sfm_dir, names, groups, db_path, work, kind, options,
                                     num_threads, say, stage)
            model_path.mkdir(parents=True, exist_ok=True)
            rec.write_binary(str(model_path))
            write_json(meta, work / "sfm_info.json", indent=None)
            write_json(key, key_path, indent=None)

        # ---- 5. queries and mapping-only points
        reg_ids = sorted(rec.reg_image_ids())
        reg_names = sorted(rec.image(i).name for i in reg_ids)
        reg_set = set(reg_names)
        unregistered = [n for n in names if n not in reg_set]
        if queries is not None:
            wanted = [str(q) for q in queries]
            missing = [q for q in wanted if q not in reg_set]
            if missing:
                say(f"{len(missing)} listed query image(s) not registered, ignored: {', '.join(missing[:10])}")
            qset = set(wanted) & reg_set
        elif query_every:
            qset = set(reg_names[::int(query_every)])
        else:
            qset = set()
        if len(reg_names) - len(qset) < 2:
            raise SceneError(f"{src}: {len(reg_names) - len(qset)} mapping image(s) left after holding out "
                             f"{len(qset)} queries from {len(reg_names)} registered images")
        mean_err = float(rec.compute_mean_reprojection_error())
        t = time.time()
        if qset:
            tri = _mapping_only_points(pycolmap, rec, qset, db_path, sfm_dir, work, options, num_threads)
            say(f"queries: {len(qset)} of {len(reg_names)} registered images"
                + (f" (every {query_every}-th)" if queries is None else " (listed)")
                + f"; points3D re-triangulated from the {len(reg_names) - len(qset)} mapping images: "
                f"{tri.num_points3D()} points (SfM model: {rec.num_points3D()}), {time.time() - t:.1f} s")
            point_rec = tri
        else:
            point_rec = rec
        stage["queries"] = time.time() - t
        pids = sorted(point_rec.points3D)
        points = np.array([point_rec.points3D[i].xyz for i in pids], np.float64).reshape(-1, 3)
        colors = np.array([point_rec.points3D[i].color for i in pids], np.uint8).reshape(-1, 3)
        if unregistered:
            say(f"{len(unregistered)} image(s) not registered (listed in scene.json): "
                f"{', '.join(unregistered[:20])}{' ...' if len(unregistered) > 20 else ''}")

        # ---- 6./7. frames (undistorted at write) and the canonical scene
        t = time.time()
        from ..data.readers.colmap import camera_to_pinhole

        cams = {}
        cam_report = []
        for cid, c in rec.cameras.items():
            cams[cid] = camera_to_pinhole(c.model.name, c.width, c.height, c.params, undistort,
                                          where=f"SfM camera {cid}")
            native, dist = cams[cid]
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

        report = SfmReport(
            out=out, num_images=len(names), num_registered=len(reg_names), unregistered=unregistered,
            num_points=len(points), num_points_sfm=int(rec.num_points3D()), mean_reprojection_error=mean_err,
            time_s=0.0, matcher=kind, matcher_reason=reason, num_models=int(meta.get("num_models", 1)),
            queries=sorted(qset), unreadable=unreadable, cameras=cam_report, stage_times=stage,
            num_pairs=int(meta.get("num_pairs", 0)), num_verified_pairs=int(meta.get("num_verified_pairs", 0)),
            reused=bool(reused), frames_from_video=frames_from_video, skipped_blurry=skipped_blurry,
        )
        scene_meta = {
            "name": name or (src.stem if from_video else src.resolve().name),
            "units": "sfm",
            "source": str(src.resolve()),
            "sfm": {
                **report.to_dict(),
                "tool": f"pycolmap {pycolmap.__version__} (SIFT, incremental mapping)",
                "options": options,
                "points3D": ("re-triangulated from mapping images only (query frames de-registered, poses fixed)"
                             if qset else "the SfM model's points (no queries)"),
                "undistortion": f"{undistort}: {camera_model} -> PINHOLE, same image size",
                "query_every": query_every,
                "cache_key": key,
            },
        }
        scene_meta["sfm"].pop("out", None)
        write_canonical_scene(out, mapping, query_frames, points, colors, meta=scene_meta, overwrite=overwrite)
        stage["write"] = time.time() - t
        report.time_s = time.time() - t_start
        # the final times also go into scene.json
        _patch_scene_json(out, {"time_s": report.time_s, "stage_times": stage})
        say(f"scene: {len(mapping)} mapping + {len(query_frames)} query images (PINHOLE, undistorted), "
            f"{len(points)} points -> {out}, {stage['write']:.1f} s")
        say(report.summary()[len("sfm: "):])
        ok = True
        return report
    finally:
        if not keep_work and (ok or work_dir is None):
            _clean_work(work, created)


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
    out = []
    if path.is_file():
        for line in path.read_text().splitlines():
            tok = line.split()
            if tok and tok[0].isdigit():
                out.append(int(tok[0]))
    return out


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _patch_scene_json(out: Path, sfm_updates: dict) -> None:
    sj = out / "scene.json"
    meta = _read_json(sj) or {}
    meta.setdefault("sfm", {}).update(to_jsonable(sfm_updates))
    write_json(meta, sj)


def _resize_copy(src: Path, dst: Path, max_side: int) -> None:
    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)  # no EXIF rotation: COLMAP reads raw pixels too
    if img is None:
        raise SceneError(f"{src}: unreadable image")
    h, w = img.shape[:2]
    s = max_side / max(h, w)
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if dst.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(dst), img, params):
        raise SceneError(f"{dst}: could not write the resized image")


def _camera_groups(names: list[str], infos: dict, camera_mode: str) -> list[list[str]]:
    if camera_mode == "single":
        return [list(names)]
    if camera_mode == "per_image":
        return [[n] for n in names]
    groups: dict = {}
    for n in names:
        w, h, exif = infos[n]
        groups.setdefault((w, h, exif), []).append(n)
    return list(groups.values())


def _reconstruct(pycolmap, sfm_dir: Path, names, groups, db_path: Path, work: Path, kind: str, options: dict,
                 num_threads: int, say, stage: dict):
    """Features, matching, incremental mapping -> (largest Reconstruction, info dict)."""
    device = pycolmap.Device.auto
    with _quiet_colmap():
        pycolmap.set_random_seed(int(options["seed"]))
        # ---- 2. features
        t = time.time()
        eo = pycolmap.FeatureExtractionOptions()
        eo.num_threads = int(num_threads)
        eo.sift.max_num_features = int(options["max_features"])
        ro = pycolmap.ImageReaderOptions()
        ro.camera_model = options["camera_model"]
        for group in groups:
            pycolmap.extract_features(db_path, sfm_dir, image_names=group, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=ro, extraction_options=eo, device=device)
        db = pycolmap.Database.open(str(db_path))
        try:
            n_img, n_kp = db.num_images(), db.num_keypoints()
            in_db = {im.name for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id) > 0}
        finally:
            db.close()
        stage["features"] = time.time() - t
        unread = [n for n in names if n not in in_db]
        if unread:
            say(f"{len(unread)} image(s) COLMAP could not read or found no features in: {', '.join(unread[:10])}"
                + (" ..." if len(unread) > 10 else ""))
        if len(in_db) < MIN_IMAGES:
            raise SceneError(f"{sfm_dir}: features in only {len(in_db)} of {len(names)} images; structure from "
                             f"motion needs at least {MIN_IMAGES} overlapping photos")
        say(f"features: {n_kp} SIFT keypoints ({n_kp / max(n_img, 1):.0f} per image), {stage['features']:.1f} s")

        # ---- 3. matching
        t = time.time()
        mo = pycolmap.FeatureMatchingOptions()
        mo.num_threads = int(num_threads)
        vo = pycolmap.TwoViewGeometryOptions()
        vo.ransac.random_seed = int(options["seed"])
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
        db = pycolmap.Database.open(str(db_path))
        try:
            n_verified = db.num_verified_image_pairs()
        finally:
            db.close()
        stage["matching"] = time.time() - t
        say(f"matching ({kind}): {num_pairs} pairs, {n_verified} verified, {stage['matching']:.1f} s")
        if n_verified == 0:
            raise SceneError(f"{sfm_dir}: the images do not match each other (0 of {num_pairs} image pairs "
                             "share a verified view); SfM needs overlapping photos of one scene")

        # ---- 4. mapping
        t = time.time()
        mp = pycolmap.IncrementalPipelineOptions()
        mp.min_model_size = MIN_IMAGES
        mp.num_threads = int(num_threads)
        mp.random_seed = int(options["seed"])
        mp.mapper.random_seed = int(options["seed"])
        mp.triangulation.random_seed = int(options["seed"])
        recs = pycolmap.incremental_mapping(db_path, sfm_dir, work / "sparse", options=mp)
        stage["mapping"] = time.time() - t
    models = sorted(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
    if not models:
        raise SceneError(f"{sfm_dir}: structure from motion found no model: the {len(names)} images do not overlap "
                         f"enough ({n_verified} of {num_pairs} pairs matched, none well enough to start a "
                         f"reconstruction of {MIN_IMAGES} images)")
    best = models[0]
    if best.num_reg_images() < MIN_IMAGES:
        raise SceneError(f"{sfm_dir}: structure from motion reconstructed only {best.num_reg_images()} of "
                         f"{len(names)} images together; it needs at least {MIN_IMAGES} overlapping photos")
    say(f"mapping: {len(models)} model(s), largest {best.num_reg_images()}/{len(names)} images, "
        f"{best.num_points3D()} points, reprojection error {best.compute_mean_reprojection_error():.3f} px, "
        f"{stage['mapping']:.1f} s" + (f" (other models: {', '.join(str(m.num_reg_images()) for m in models[1:])} "
                                       "images, not kept)" if len(models) > 1 else ""))
    shutil.rmtree(work / "sparse", ignore_errors=True)
    info = {"num_models": len(models), "num_pairs": num_pairs, "num_verified_pairs": n_verified,
            "other_models": [m.num_reg_images() for m in models[1:]]}
    return best, info


def _mapping_only_points(pycolmap, rec, qset: set, db_path: Path, sfm_dir: Path, work: Path, options: dict,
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
    with _quiet_colmap():
        tri = pycolmap.triangulate_points(mrec, str(db_path), str(sfm_dir), str(out), clear_points=True,
                                          options=opts, refine_intrinsics=False)
    qids = {rec.image(i).image_id for i in rec.reg_image_ids() if rec.image(i).name in qset}
    bad = [pid for pid, p in tri.points3D.items() if any(el.image_id in qids for el in p.track.elements)]
    if bad:  # cannot happen (the query frames are not registered); kept as a guard
        for pid in bad:
            tri.delete_point3D(pid)
    return tri


# --------------------------------------------------------------------------- CLI


def sfm_command(args: argparse.Namespace) -> int:
    """``gsplatloc sfm INPUT --out SCENE [--fps F] [--query-every K] [--matcher M] [--max-side PX]``."""
    src = Path(args.input)
    if not src.exists():
        raise SceneError(f"{src}: no such folder or video")
    report = run_sfm(
        src, args.out,
        query_every=getattr(args, "query_every", None),
        matcher=getattr(args, "matcher", "auto") or "auto",
        max_side=getattr(args, "max_side", None),
        fps=float(getattr(args, "fps", 2.0) or 2.0),
        progress=True,
    )
    if report.unregistered:
        print(f"warning: {len(report.unregistered)} of {report.num_images} images did not register "
              f"(listed in {Path(args.out) / 'scene.json'} under sfm.unregistered)")
    return 0
