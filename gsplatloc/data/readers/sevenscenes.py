"""Microsoft 7-Scenes, original layout.

    SCENE/seq-XX/frame-XXXXXX.color.png   (or .color.jpg, e.g. kapture's re-encoding)
    SCENE/seq-XX/frame-XXXXXX.depth.png   16-bit millimetres, 65535 (and 0) = invalid
    SCENE/seq-XX/frame-XXXXXX.pose.txt    4x4 camera-to-world, OpenCV camera axes, metres
    SCENE/TrainSplit.txt, TestSplit.txt   "sequence1", "sequence4", ... (one per line)

A folder holding exactly one such scene (e.g. the dataset's ``stairs/`` inside a download
folder) is accepted too.

Intrinsics. The dataset page gives only "principal point (320,240), focal length (585,585)",
which is the *depth* camera; the RGB camera is a separate, unregistered sensor. Common
practice for RGB (hloc's 7-Scenes cameras ``SIMPLE_PINHOLE 640 480 525 320 240``, DSAC*,
ACE) is focal 525 with the principal point at the image centre; that is the default here
(``focal``, ``principal_point`` options override). (320, 240) is read as the image centre
of a 640x480 image in the COLMAP convention (top-left pixel centre at (0.5, 0.5)); the
0.5 px ambiguity of the published value is far below its calibration accuracy.

Depth. The depth camera (585, (320, 240)) is not registered to the RGB camera. Each frame
carries ``depth_calibration`` for it, so ``Frame.load_depth`` resamples the depth into the
RGB camera (nearest neighbour) assuming both sensors share the optical centre and axes,
i.e. ignoring the ~2.5 cm Kinect baseline; the depth then covers the central 525/585 of
the RGB image and is 0 (invalid) outside. Checked on the stairs sample (12 frames,
alignment of depth edges with image edges): depth focal 585 aligns best (525, 555, 565,
605, 615 all worse), and a residual shift of about +10 px (8-12) in x and +2 px (0-4) in
y remains, about the same for edges at 1-1.5, 1.5-2.2 and 2.2-3 m (so mostly an offset,
not baseline parallax). It is not
applied by default (one scene's frames are too little evidence for a dataset constant);
``depth_principal_point=(330, 242)`` applies it. The misregistration moves the colours of
the initial points by that much, which 3DGS optimisation corrects; nothing else reads
depth at localization time. ``register_depth=False`` uses the raw depth as if registered.

Initial points: with ``sfm`` (a COLMAP model folder, e.g. hloc's 7-Scenes SfM models) or a
``sparse/0`` / ``sparse`` model inside the scene, its points3D; otherwise the mapping
frames' depth back-projected and voxel-downsampled (:func:`backproject_depth`).
"""
from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ...errors import SceneError
from ...geometry import c2w_to_w2c, is_rotation, orthonormalize
from ..scene import Camera, Distortion, Frame, Scene
from ..depth import backproject_depth
from .common import no_points, reconstruction_points, split_every

log = logging.getLogger(__name__)

RGB_FOCAL = 525.0
DEPTH_FOCAL = 585.0
PRINCIPAL_POINT = (320.0, 240.0)
WIDTH, HEIGHT = 640, 480

_SEQ = re.compile(r"^seq-(\d+)$")
_FRAME = re.compile(r"^frame-(\d+)\.pose\.txt$")
_SPLIT = re.compile(r"^sequence\s*(\d+)$", re.IGNORECASE)


def _is_scene(path: Path) -> bool:
    if (path / "TrainSplit.txt").is_file() or (path / "TestSplit.txt").is_file():
        return any(_SEQ.match(p.name) for p in path.iterdir() if p.is_dir())
    for p in path.iterdir():
        if p.is_dir() and _SEQ.match(p.name) and any(p.glob("frame-*.pose.txt")):
            return True
    return False


def scene_root(path: Path) -> Optional[Path]:
    """``path`` if it is a 7-Scenes scene, or its only sub-folder that is one."""
    path = Path(path)
    if not path.is_dir():
        return None
    if _is_scene(path):
        return path
    subs = [p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".") and _is_scene(p)]
    return subs[0] if len(subs) == 1 else None


def detect(path: Path) -> bool:
    return scene_root(path) is not None


def _split(path: Path, known: set[int]) -> list[int]:
    out = []
    for i, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        m = _SPLIT.match(s)
        if not m:
            raise SceneError(f"{path}:{i}: malformed split line {s!r} (expected e.g. sequence1)")
        seq = int(m.group(1))
        if seq not in known:
            raise SceneError(f"{path}:{i}: {s} has no seq-{seq:02d} folder")
        out.append(seq)
    return out


def read_pose(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A 7-Scenes pose.txt (4x4 camera-to-world) -> world-to-camera (R, t)."""
    try:
        vals = np.array([float(v) for v in path.read_text().split()], dtype=np.float64)
    except ValueError:
        raise SceneError(f"{path}: malformed pose (expected 16 numbers, a 4x4 camera-to-world matrix)") from None
    if vals.size != 16:
        raise SceneError(f"{path}: malformed pose ({vals.size} numbers, expected 16)")
    M = vals.reshape(4, 4)
    if not np.all(np.isfinite(M)):
        raise SceneError(f"{path}: pose is not finite")
    if not is_rotation(M[:3, :3], 1e-2):
        raise SceneError(f"{path}: pose is not a rotation (R R^T != I or det != 1)")
    M[:3, :3] = orthonormalize(M[:3, :3])
    return c2w_to_w2c(M)


def read(
    path: Path,
    focal: float = RGB_FOCAL,
    principal_point: Sequence[float] = PRINCIPAL_POINT,
    depth_focal: float = DEPTH_FOCAL,
    depth_principal_point: Optional[Sequence[float]] = None,
    register_depth: bool = True,
    sfm: Optional[str] = None,
    use_depth: bool = True,
    test_every: Optional[int] = None,
) -> Scene:
    """Read a 7-Scenes scene. Without split files, ``test_every`` (k: every k-th frame
    in sorted order is a query) or else no queries."""
    given = Path(path)
    root = scene_root(given)
    if root is None:
        if not given.is_dir():
            raise SceneError(f"{given}: no such scene folder")
        raise SceneError(f"{given}: not a 7-Scenes scene (no seq-XX folders with frame-XXXXXX.pose.txt)")
    seqs = {int(_SEQ.match(p.name).group(1)): p for p in root.iterdir() if p.is_dir() and _SEQ.match(p.name)}
    if not seqs:
        raise SceneError(f"{root}: no seq-XX folders")
    cx, cy = (float(v) for v in principal_point)
    cam = Camera(WIDTH, HEIGHT, float(focal), float(focal), cx, cy)
    dcal = None
    if register_depth and use_depth:
        dcx, dcy = (float(v) for v in (depth_principal_point or (cx, cy)))
        Kd = Camera(WIDTH, HEIGHT, float(depth_focal), float(depth_focal), dcx, dcy).K
        dcal = Distortion(K=tuple(Kd.ravel().tolist()), coeffs=(0.0, 0.0, 0.0, 0.0))
    frames_by_seq = {seq: _sequence_frames(seqs[seq], cam, dcal, use_depth) for seq in sorted(seqs)}
    if not any(frames_by_seq.values()):
        raise SceneError(f"{root}: no frames (frame-XXXXXX.pose.txt) in the seq-XX folders")
    mapping, queries, split = _train_test(root, frames_by_seq, test_every)
    if not mapping:
        raise SceneError(f"{root}: no mapping frames (check TrainSplit.txt)")
    points, colors, source = _initial_points(root, sfm, mapping, use_depth)
    return Scene(
        name=root.resolve().name, root=root, mapping=mapping, queries=queries, points=points, colors=colors,
        units="metres", format="7scenes",
        meta={"split": split, "intrinsics": f"RGB f={focal} pp=({cx},{cy}); depth f={depth_focal}"
              + (" resampled into RGB (shared centre assumed)" if dcal else " used as registered"),
              "points_source": source},
    )


def _sequence_frames(d: Path, cam: Camera, dcal: Optional[Distortion], use_depth: bool) -> list[Frame]:
    """The frames of one seq-XX folder in frame order (each pose.txt with its colour image)."""
    poses = sorted((int(m.group(1)), p) for p in d.iterdir() if (m := _FRAME.match(p.name)))
    out = []
    for idx, pose_path in poses:
        stem = f"frame-{idx:06d}"
        color = next((d / f"{stem}.color.{e}" for e in ("png", "jpg", "jpeg") if (d / f"{stem}.color.{e}").is_file()), None)
        if color is None:
            raise SceneError(f"{d / (stem + '.color.png')}: image absent (its pose file exists)")
        depth = d / f"{stem}.depth.png"
        R, t = read_pose(pose_path)
        out.append(Frame(
            name=f"{d.name}/{color.name}", image_path=color, camera=cam, R=R, t=t,
            depth_path=depth if (use_depth and depth.is_file()) else None, depth_scale=1000.0,
            depth_calibration=dcal,
        ))
    return out


def _train_test(root: Path, frames_by_seq: dict[int, list[Frame]],
                test_every: Optional[int]) -> tuple[list[Frame], list[Frame], str]:
    """(mapping, queries, split description): by TrainSplit.txt / TestSplit.txt when
    either exists, else every ``test_every``-th frame of all sequences, else no queries."""
    train_f, test_f = root / "TrainSplit.txt", root / "TestSplit.txt"
    known = set(frames_by_seq)
    if train_f.is_file() or test_f.is_file():
        test = _split(test_f, known) if test_f.is_file() else []
        train = _split(train_f, known) if train_f.is_file() else [s for s in sorted(known) if s not in test]
        mapping = [f for s in sorted(set(train)) for f in frames_by_seq[s]]
        queries = [f for s in sorted(set(test)) for f in frames_by_seq[s]]
        return mapping, queries, f"TrainSplit {sorted(set(train))} / TestSplit {sorted(set(test))}"
    k = int(test_every) if test_every else 0
    mapping, queries = split_every([f for s in sorted(known) for f in frames_by_seq[s]], k)
    return mapping, queries, (f"every {k}-th frame" if k else "none (no split files)")


def _initial_points(root: Path, sfm: Optional[str], mapping: list[Frame],
                    use_depth: bool) -> tuple[np.ndarray, np.ndarray, str]:
    """(xyz [P,3], rgb [P,3] uint8, source): the points of the SfM model ``sfm`` (or of
    ``root/sparse[/0]`` when it has points3D), else the mapping depth back-projected."""
    model = Path(sfm) if sfm else next((m for m in (root / "sparse" / "0", root / "sparse")
                                        if (m / "points3D.bin").is_file() or (m / "points3D.txt").is_file()), None)
    if model is not None:
        from .colmap import load_reconstruction

        if not model.is_dir():
            raise SceneError(f"{model}: no such SfM model folder")
        return (*reconstruction_points(load_reconstruction(model)), f"SfM model {model}")
    if use_depth:
        return (*backproject_depth(mapping), "depth back-projection")
    return (*no_points(), "none")
