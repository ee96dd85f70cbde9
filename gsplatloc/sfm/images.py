"""Step 1 of :mod:`gsplatloc.sfm.pipeline`: the images SfM runs on (a folder, or the sharp
frames of a video), which of them are readable, the upright / resized copies SfM reads,
and their grouping into SfM cameras."""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2

from ..data.imageio import image_header, list_images, read_image
from ..errors import SceneError
from ..util import file_stamp, write_json
from .job import SfmJob
from .reconstruct import MIN_IMAGES, listed
from .workdir import read_json

__all__ = ["InputImages", "camera_groups", "image_info", "input_images", "readable_images", "sfm_images"]

EXIF_FOCAL_LENGTH = 37386  # EXIF tag number of the lens focal length (mm)


@dataclass
class InputImages:
    """The images SfM runs on: ``folder`` (the input, or the frames cut from a video)."""

    folder: Path
    from_video: bool = False
    frames_from_video: int = 0
    skipped_blurry: list[int] = field(default_factory=list)


def image_info(path: Path) -> Optional[tuple[int, int, tuple]]:
    """(width, height, (make, model, focal)) from the file header, None if unreadable."""
    from PIL import Image

    try:
        hdr = image_header(path)
        w, h = hdr.width, hdr.height
        make, model = hdr.make_model
        try:
            focal = f"{float(hdr.tags[EXIF_FOCAL_LENGTH]):.3f}" if EXIF_FOCAL_LENGTH in hdr.tags else ""
        except (TypeError, ValueError, ZeroDivisionError):
            focal = ""
        with Image.open(path) as im:
            im.verify()  # PNG: chunk CRCs; a truncated JPEG passes here and is caught after extraction
        return int(w), int(h), (make, model, focal)
    except Exception:
        return None


def input_images(job: SfmJob) -> InputImages:
    """The image folder, or for a video the sharp frames cut from it (reused from
    ``work/frames`` when extracted from the same video with the same options)."""
    src = job.src
    if not src.is_file():
        return InputImages(src)
    from .video import extract_frames, is_video

    if not is_video(src):
        raise SceneError(f"{src}: not a folder of images or a video file "
                         f"(video extensions: .mp4 .mov .avi .mkv ...)")
    t = time.time()
    vkey = {"video": file_stamp(src), "fps": job.fps, "blur_threshold": job.blur_threshold}
    frames_dir = job.work / "frames"
    vkey_path = job.work / "frames_key.json"
    if frames_dir.is_dir() and vkey_path.is_file() and read_json(vkey_path) == vkey:
        job.say(f"video: reusing {len(list_images(frames_dir))} extracted frames in {frames_dir}")
    else:
        shutil.rmtree(frames_dir, ignore_errors=True)
        vkey_path.unlink(missing_ok=True)
        extract_frames(src, frames_dir, fps=job.fps, blur_threshold=job.blur_threshold, progress=job.progress)
        write_json(vkey, vkey_path, indent=None)
    job.stage["frames"] = time.time() - t
    return InputImages(frames_dir, True, len(list_images(frames_dir)),
                       _read_skipped(frames_dir / "skipped_frames.txt"))


def readable_images(job: SfmJob, img_dir: Path) -> tuple[list[str], dict, list[str]]:
    """(readable image names, name -> (width, height, EXIF camera), unreadable names);
    fewer than MIN_IMAGES images (readable or not) is a SceneError."""
    names = list_images(img_dir)
    if len(names) < MIN_IMAGES:
        raise SceneError(f"{job.src}: {len(names)} image(s); structure from motion needs at least "
                         f"{MIN_IMAGES} overlapping photos")
    infos = {n: image_info(img_dir / n) for n in names}
    unreadable = [n for n in names if infos[n] is None]
    names = [n for n in names if infos[n] is not None]
    if unreadable:
        job.say(f"{len(unreadable)} unreadable image(s) left out: {listed(unreadable)}")
    if len(names) < MIN_IMAGES:
        raise SceneError(f"{job.src}: {len(names)} readable image(s); structure from motion needs at least "
                         f"{MIN_IMAGES} overlapping photos")
    return names, infos, unreadable


def sfm_images(job: SfmJob, img_dir: Path, names: list[str], infos: dict, reused: bool) -> Path:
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


def camera_groups(names: list[str], infos: dict, camera_mode: str) -> list[list[str]]:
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


def _read_skipped(path: Path) -> list[int]:
    """Frame indices listed in a video's ``skipped_frames.txt`` ([] when absent)."""
    out = []
    if path.is_file():
        for line in path.read_text().splitlines():
            tok = line.split()
            if tok and tok[0].isdigit():
                out.append(int(tok[0]))
    return out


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
