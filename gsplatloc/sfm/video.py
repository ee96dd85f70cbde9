"""Frames from a video for structure from motion (``gsplatloc sfm VIDEO --fps F``).

:func:`extract_frames` decodes the video once with OpenCV and cuts it into slots of
1/``fps`` seconds. In each slot it keeps the sharpest frame (sharpness = variance of the
Laplacian of the grey frame, measured at a fixed working size so that it does not
depend on the resolution), so a momentary shake inside a slot costs nothing. A slot
whose best frame is still blurry is skipped: its sharpness is compared with the median
sharpness of its neighbouring slots (``window`` on each side), and it is dropped when
below ``blur_threshold`` times that median. The threshold is therefore relative and
adapts to the video (a plain wall and a textured shelf have very different absolute
Laplacian variances, but neighbouring slots see similar content).

Frames are written as ``frame_NNNNNN.jpg`` (JPEG quality 95), NNNNNN the frame index in
the video, so names sort in time order and the SfM matcher sees a numbered sequence.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..errors import SceneError

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".mts", ".3gp")
SHARPNESS_SIDE = 640  # sharpness is measured on the frame resized to this longer side

__all__ = ["extract_frames", "sharpness", "is_video", "VIDEO_EXTENSIONS"]


def is_video(path) -> bool:
    """A file with a video extension."""
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def sharpness(img: np.ndarray) -> float:
    """Variance of the Laplacian of ``img`` (BGR / RGB / grey), at a fixed working size."""
    grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape[:2]
    s = SHARPNESS_SIDE / max(h, w)
    if s < 1.0:
        grey = cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F, ksize=3).var())


def extract_frames(
    video,
    out_dir,
    fps: float = 2.0,
    blur_threshold: float = 0.5,
    window: int = 3,
    max_frames: Optional[int] = None,
    progress: bool = False,
) -> list[Path]:
    """Extract sharp frames of ``video`` at about ``fps`` frames per second into ``out_dir``.

    blur_threshold: a slot's best frame is skipped when its sharpness is below this
        fraction of the median sharpness of the ``window`` slots on each side (0 keeps
        every slot).
    max_frames: stop after this many slots (None: the whole video).
    Returns the written frame paths in time order. The list of skipped slots goes to
    ``out_dir/skipped_frames.txt`` (frame index and the sharpness ratio), so nothing
    is dropped silently.
    """
    video, out_dir = Path(video), Path(out_dir)
    if not video.is_file():
        raise SceneError(f"{video}: video not found")
    if not (fps > 0 and math.isfinite(fps)):
        raise SceneError(f"--fps must be positive, got {fps}")
    if not (0.0 <= blur_threshold < 1.0):
        raise SceneError(f"blur_threshold must be in [0, 1), got {blur_threshold}")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise SceneError(f"{video}: cannot open the video (unsupported codec or not a video)")
    native = cap.get(cv2.CAP_PROP_FPS)
    if not (native and math.isfinite(native) and native > 0):
        native = 30.0
        log.warning("%s: the video reports no frame rate; assuming 30 fps", video)
    step = max(1.0, native / fps)  # frames per slot
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        slots = _sharpest_per_slot(cap, step, out_dir, max_frames)
    finally:
        cap.release()
    if not slots.written:
        raise SceneError(f"{video}: no frame could be decoded")
    keep, ratios = blur_keep(np.array([s for _, s in slots.best]), blur_threshold, window)
    skipped = [(slots.best[i][0], ratios[i]) for i in np.nonzero(~keep)[0]]
    for i in np.nonzero(~keep)[0]:
        slots.written[i].unlink(missing_ok=True)
    (out_dir / "skipped_frames.txt").write_text(
        "# frame index, sharpness / neighbours' median (skipped below %.2f)\n" % blur_threshold
        + "".join(f"{fi} {r:.3f}\n" for fi, r in skipped))
    kept = [p for p, k in zip(slots.written, keep) if k]
    if progress:
        print(f"video: {slots.num_frames} frames at {native:.2f} fps -> {len(slots.best)} slots of {step:.1f} frames, "
              f"{len(kept)} kept, {len(skipped)} skipped as blurry"
              + (f" ({', '.join(str(f) for f, _ in skipped[:8])}{', ...' if len(skipped) > 8 else ''})"
                 if skipped else ""), flush=True)
    return kept


class _Slots:
    """The sharpest frame of each slot, written as it closes: ``best`` (frame index,
    sharpness) and ``written`` (path) per slot, ``num_frames`` decoded."""

    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.best: list[tuple[int, float]] = []
        self.written: list[Path] = []
        self.num_frames = 0
        self.slot, self.idx, self.score, self.img = -1, -1, -1.0, None

    def close_slot(self) -> None:
        """Write the current slot's sharpest frame (if any)."""
        if self.img is None:
            return
        path = self.out_dir / f"frame_{self.idx:06d}.jpg"
        if not cv2.imwrite(str(path), self.img, [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise SceneError(f"{path}: could not write the frame")
        self.best.append((self.idx, self.score))
        self.written.append(path)


def _sharpest_per_slot(cap, step: float, out_dir: Path, max_frames: Optional[int]) -> _Slots:
    """One pass over ``cap``: frame i is in slot floor(i / step); each slot's sharpest
    frame is written to ``out_dir``; stops after ``max_frames`` slots."""
    slots = _Slots(out_dir)
    idx = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        slot = int(idx // step)
        if slot != slots.slot:
            slots.close_slot()
            if max_frames is not None and len(slots.written) >= max_frames:
                slots.img = None
                break
            slots.slot, slots.idx, slots.score, slots.img = slot, -1, -1.0, None
        s = sharpness(frame)
        if s > slots.score:
            slots.idx, slots.score, slots.img = idx, s, frame
        idx += 1
    slots.close_slot()
    slots.num_frames = idx
    return slots


def blur_keep(scores: np.ndarray, blur_threshold: float, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(keep [N] bool, ratio [N]) for slot sharpness ``scores`` [N]: ratio = score / median
    of the ``window`` neighbours on each side (1 when undefined); kept when ratio >=
    ``blur_threshold`` (all kept for threshold 0 or at most 2 slots)."""
    keep = np.ones(len(scores), bool)
    ratios = np.ones(len(scores))
    if blur_threshold > 0 and len(scores) > 2:
        for i in range(len(scores)):
            nb = np.r_[scores[max(0, i - window):i], scores[i + 1:i + 1 + window]]
            med = float(np.median(nb)) if nb.size else 0.0
            ratios[i] = scores[i] / med if med > 0 else 1.0
            keep[i] = ratios[i] >= blur_threshold
    return keep, ratios
