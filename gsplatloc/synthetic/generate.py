"""The generated room: the project's embedded demo scene and the fixture of later tests.

A metric room (floor, four walls, ceiling and a few furniture-like boxes rotated about
the vertical axis) is ray-cast exactly with vectorised numpy. Every face carries one of
the photos that ship inside scikit-image's wheel (read from the installed package
folder, never downloaded), mapped with a metric texel size, mirror-tiled, looked up
trilinearly in a mip pyramid (footprint-based level of detail) and 3x3-supersampled on
the pixels that straddle a face boundary, so images look like photos rather than
aliased noise. Colour is a function of the surface point only (a Lambertian world with
one fixed shading factor per face), so photometric alignment between views is exact up
to anti-aliasing.

Poses follow docs/conventions.md (world-to-camera, OpenCV axes, world z up) and
pixels the COLMAP convention: pixel (u, v) is the ray ``K^-1 [u+0.5, v+0.5, 1]``.
Depth is the camera-space Z of the surface hit by the pixel-centre ray.

Python use::

    make_scene("out/room", seed=0)                 # the canonical scene on disk
    gen = generate(seed=0)                         # the same in memory: frames, images,
                                                   # depths, points, gen.room
    room, map_poses, query_poses = layout(seed=0)  # geometry and poses, no rendering
    rgb, depth = render_view(room, R, t, camera)   # ray-cast any pose (e.g. perturbed)
    room = room_of_scene("out/room")               # the room behind a written scene

``gsplatloc make-scene OUT [--seed N]`` calls :func:`make_scene`.
"""
from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import SceneError
from ..geometry import look_at, rotation_from_axis_angle
from ..data.scene import Camera, Frame
from ..util.device import usable_cpus

from .room import Room, make_room, render_view
from .textures import texture_credit, texture_set

# --------------------------------------------------------------------------- trajectories


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, std: float, harmonics: int = 5) -> np.ndarray:
    """Periodic smooth random signal over s in [0,1) with standard deviation ~``std``."""
    m = np.arange(1, harmonics + 1)
    amp = rng.normal(size=(2, harmonics)) / m ** 1.5
    ph = 2 * np.pi * m[:, None] * s
    sig = (amp[0][:, None] * np.cos(ph) + amp[1][:, None] * np.sin(ph)).sum(0)
    norm = math.sqrt(0.5 * float((amp ** 2).sum()))
    return sig * (std / max(norm, 1e-9))


def trajectory(room: Room, num: int, kind: str = "mapping", seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Hand-held-like poses (R, t) world-to-camera on a closed loop around the room centre.

    ``mapping``: an ellipse with semi-axes 0.22 x 0.20 of the room (1.1 x 0.8 m in the
    default room), at 1.45 m, the camera looking across the room (towards the far side of
    the loop, 10 deg down) with a slow +-45 deg sweep (two cycles per loop), plus smooth
    periodic jitter in position (+-6 %), height (+-7 cm), yaw (+-6 deg), pitch (+-6 deg)
    and roll (+-2.5 deg). ``query``: a separate walk on a tighter ellipse (0.6 of the
    mapping semi-axes) at 1.25 m, with its own phase, sweep (+-35 deg) and jitter, so
    that no query pose is near a mapping pose yet every query looks at mapped surfaces.
    """
    if kind not in ("mapping", "query"):
        raise SceneError(f"unknown trajectory kind {kind!r} (mapping or query)")
    rng = np.random.default_rng([int(seed), 2 if kind == "mapping" else 3])
    sx, sy, sz = room.size
    cx, cy = sx / 2, sy / 2
    mapping = kind == "mapping"
    rx, ry = (0.22 * sx, 0.20 * sy) if mapping else (0.13 * sx, 0.12 * sy)
    height = min(1.45, 0.56 * sz) if mapping else min(1.25, 0.48 * sz)
    phase0 = rng.uniform(0, 2 * np.pi)
    s = (np.arange(num) + (0.0 if mapping else 0.5)) / num
    ang = 2 * np.pi * s + phase0 + _smooth_noise(rng, s, 0.03)
    rad = 1.0 + _smooth_noise(rng, s, 0.06)
    pos = np.stack([cx + rx * rad * np.cos(ang), cy + ry * rad * np.sin(ang),
                    height + _smooth_noise(rng, s, 0.07)], axis=1)
    sweep_amp = math.radians(45 if mapping else 35)
    sweep = sweep_amp * np.sin(2 * np.pi * 2 * s + rng.uniform(0, 2 * np.pi))
    # look across the room (towards the far side of the loop), sweeping left and right
    yaw = np.arctan2(np.sin(ang) * ry, np.cos(ang) * rx) + np.pi + sweep + _smooth_noise(rng, s, math.radians(6))
    pitch = math.radians(-10) + _smooth_noise(rng, s, math.radians(6))
    roll = _smooth_noise(rng, s, math.radians(2.5))
    poses = []
    for i in range(num):
        fwd = np.array([math.cos(pitch[i]) * math.cos(yaw[i]), math.cos(pitch[i]) * math.sin(yaw[i]),
                        math.sin(pitch[i])])
        R, _ = look_at(pos[i], pos[i] + fwd)
        R = rotation_from_axis_angle(np.array([0.0, 0.0, roll[i]])) @ R  # roll about the optical axis
        poses.append((R, -R @ pos[i]))
    return poses


# --------------------------------------------------------------------------- scene


@dataclass
class SyntheticConfig:
    """Parameters of the generated room scene (all metric; defaults = the demo scene).

    60 mapping frames on one loop are 6 deg / ~9 cm apart (horizontal field of view
    63 deg), so every wall is seen from many views with strong overlap, enough for a
    Gaussian map while keeping mapping fast; 18 queries give stable medians and
    recalls. 525 px at 640x480 is the Kinect/7-Scenes focal length.
    """

    width: int = 640
    height: int = 480
    focal: Optional[float] = None  # None: 525 px scaled by width/640
    num_mapping: int = 60
    num_query: int = 18
    room_size: tuple = (5.0, 4.0, 2.6)
    min_clearance: float = 0.35  # metres from any camera centre to any surface
    point_stride: int = 4  # pixel stride of the depth back-projection for points3D
    voxel: float = 0.06  # metres, voxel-downsampling of points3D (~27k points at the defaults)
    edge_samples: int = 3  # sub-pixel rays per side on face-boundary pixels
    workers: int = min(2, usable_cpus())  # render threads (output does not depend on it)
    textures: str = "A"
    """Photo texture set: "A" (the default room's) or "B" (no photo in common with "A")."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name in ("width", "height", "num_mapping", "num_query", "point_stride", "edge_samples", "workers"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
                raise SceneError(f"{name} must be an integer, got {val!r}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise SceneError(f"image size must be positive, got {self.width}x{self.height}")
        if self.width < 16 or self.height < 16:
            raise SceneError(f"image size {self.width}x{self.height} too small (at least 16x16)")
        if self.focal is not None and not (np.isfinite(self.focal) and self.focal > 0):
            raise SceneError(f"focal length must be positive, got {self.focal}")
        if int(self.num_mapping) < 3:
            raise SceneError(f"num_mapping must be at least 3, got {self.num_mapping}")
        if int(self.num_query) < 1:
            raise SceneError(f"num_query must be at least 1, got {self.num_query}")
        texture_set(self.textures)
        if not (self.voxel > 0 and self.point_stride >= 1 and self.edge_samples >= 1 and self.workers >= 1):
            raise SceneError("voxel, point_stride, edge_samples and workers must be positive")

    def camera(self) -> Camera:
        f = float(self.focal) if self.focal is not None else 525.0 * self.width / 640.0
        return Camera(int(self.width), int(self.height), f, f, self.width / 2.0, self.height / 2.0)


@dataclass
class GeneratedScene:
    """In-memory result of :func:`generate` (what :func:`make_scene` writes).

    Frames' ``image_path`` / ``depth_path`` are relative to the scene folder (they exist
    once written); use ``images[name]`` / ``depths[name]`` in memory."""

    room: Room
    config: SyntheticConfig
    seed: int
    mapping: list[Frame]
    queries: list[Frame]
    images: dict  # name -> RGB uint8 [H,W,3]
    depths: dict  # name -> float32 [H,W] metres (camera Z)
    points: np.ndarray  # [P,3] float64
    colors: np.ndarray  # [P,3] uint8

    def meta(self) -> dict:
        credits = {k: texture_credit(k) for k in self.room.textures_used()}
        return {
            "name": "generated_room",
            "units": "metres",
            "license": "CC0-1.0 (generated by gsplatloc); textures: scikit-image sample images, "
                       "CC0 / public domain: " + "; ".join(f"{k}: {v}" for k, v in credits.items()),
            "seed": self.seed,
            "generator": {"module": "gsplatloc.synthetic",
                          **{k: (list(v) if isinstance(v, tuple) else v)
                             for k, v in dataclasses.asdict(self.config).items()
                             if k != "workers" and not (k == "textures" and v == "A")},
                          "room": self.room.describe()},
        }


def _check_seed(seed) -> int:
    try:
        s = int(seed)
    except (TypeError, ValueError):
        raise SceneError(f"seed must be an integer, got {seed!r}") from None
    if s < 0:
        raise SceneError(f"seed must be non-negative, got {s}")
    return s


def layout(seed: int = 0, config: Optional[SyntheticConfig] = None):
    """(room, mapping poses, query poses) of the scene for ``seed``: what :func:`generate`
    renders, without rendering. The furniture is re-drawn (deterministically) until every
    camera keeps ``min_clearance`` from every surface. Poses are (R, t) world-to-camera."""
    cfg = config or SyntheticConfig()
    seed = _check_seed(seed)
    for attempt in range(20):
        room = make_room(seed * 1000 + attempt if attempt else seed, cfg.room_size, textures=cfg.textures)
        room = dataclasses.replace(room, seed=seed)
        mp = trajectory(room, cfg.num_mapping, "mapping", seed)
        qp = trajectory(room, cfg.num_query, "query", seed)
        centres = np.array([-R.T @ t for R, t in mp + qp])
        if room.clearance(centres).min() >= cfg.min_clearance:
            return room, mp, qp
    raise SceneError(f"could not place the furniture {cfg.min_clearance} m away from the cameras "
                     f"in a {cfg.room_size} m room (seed {seed})")


def generate(seed: int = 0, config: Optional[SyntheticConfig] = None, **overrides) -> GeneratedScene:
    """Render the room scene for ``seed`` in memory (no files). ``overrides`` set
    :class:`SyntheticConfig` fields (e.g. ``width=160, height=120, num_mapping=12``)."""
    seed = _check_seed(seed)
    try:
        cfg = dataclasses.replace(config or SyntheticConfig(), **overrides)
    except TypeError:
        known = {f.name for f in dataclasses.fields(SyntheticConfig)}
        raise SceneError(f"unknown scene option(s) {sorted(set(overrides) - known)} "
                         f"(known: {', '.join(sorted(known))})") from None
    cfg.validate()
    cam = cfg.camera()
    room, mp, qp = layout(seed, cfg)
    names = [f"map_{i:04d}.png" for i in range(len(mp))] + [f"query_{i:04d}.png" for i in range(len(qp))]
    poses = mp + qp

    def one(i):
        R, t = poses[i]
        return render_view(room, R, t, cam, edge_samples=cfg.edge_samples, return_faces=True)

    if cfg.workers > 1 and len(poses) > 2:
        with ThreadPoolExecutor(cfg.workers) as ex:
            rendered = list(ex.map(one, range(len(poses))))
    else:
        rendered = [one(i) for i in range(len(poses))]

    images, depths, frames = {}, {}, []
    for (R, t), name, (rgb, depth, _, _) in zip(poses, names, rendered):
        images[name] = rgb
        depths[name] = depth
        frames.append(Frame(name, Path("images") / name, cam, R, t,
                            depth_path=Path("depths") / f"{Path(name).stem}.png"))
    points, colors = _points_from_depth(room, cam, poses[: len(mp)], rendered[: len(mp)], cfg)
    return GeneratedScene(room, cfg, seed, frames[: len(mp)], frames[len(mp):], images, depths, points, colors)


def _points_from_depth(room: Room, cam: Camera, poses, rendered, cfg: SyntheticConfig):
    """Back-project mapping depth on a pixel stride (skipping face-boundary pixels),
    voxel-downsample (one exact surface sample per voxel, its rendered colour)."""
    st = int(cfg.point_stride)
    vs, us = np.mgrid[st // 2:cam.height:st, st // 2:cam.width:st]
    xs = (us + 0.5 - cam.cx) / cam.fx
    ys = (vs + 0.5 - cam.cy) / cam.fy
    pts, cols = [], []
    for (R, t), (rgb, depth, _, edge) in zip(poses, rendered):
        z = depth[vs, us].astype(np.float64)
        ok = ~edge[vs, us] & (z > 0)
        Xc = np.stack([xs[ok] * z[ok], ys[ok] * z[ok], z[ok]], axis=1)
        pts.append((Xc - t) @ R)  # R^T (Xc - t)
        cols.append(rgb[vs[ok], us[ok]])
    P = np.concatenate(pts)
    Cc = np.concatenate(cols)
    key = np.floor(P / cfg.voxel).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, first = np.unique(flat, return_index=True)
    return P[first], Cc[first]


def make_scene(out, seed: int = 0, width: int = 640, height: int = 480, num_mapping: int = 60,
               num_query: int = 18, overwrite: bool = False, **options) -> Path:
    """Generate the room for ``seed`` and write it as a canonical scene at ``out``.

    Writes images/ (lossless PNG), sparse/0 (COLMAP text: PINHOLE camera, every pose,
    points3D from the mapping frames only), test.txt (the queries), depths/ (16-bit
    millimetres of camera Z) and scene.json. ``options`` set other
    :class:`SyntheticConfig` fields. ``out`` must not exist, or be an empty folder,
    unless ``overwrite``. Returns ``out``.
    """
    from ..data.writer import check_output_folder

    out = Path(out)
    check_output_folder(out, overwrite, "pass overwrite=True (--overwrite) or choose another folder")
    gen = generate(seed, width=width, height=height, num_mapping=num_mapping, num_query=num_query, **options)
    return write_generated(gen, out, overwrite=overwrite)


def write_generated(gen: GeneratedScene, out, overwrite: bool = False) -> Path:
    """Write a :class:`GeneratedScene` as a canonical scene (see :func:`make_scene`)."""
    from ..data.writer import write_canonical_scene

    return write_canonical_scene(Path(out), gen.mapping, gen.queries, gen.points, gen.colors,
                                 images=gen.images, depths=gen.depths, meta=gen.meta(), overwrite=overwrite)


def room_of_scene(scene_dir) -> Room:
    """The :class:`Room` behind a scene written by :func:`make_scene` (from its
    scene.json), e.g. to ray-cast it at poses other than the written ones."""
    import json

    path = Path(scene_dir) / "scene.json"
    try:
        meta = json.loads(path.read_text())
        gen = meta["generator"]
        fields = {f.name for f in dataclasses.fields(SyntheticConfig)}
        cfg = SyntheticConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in gen.items() if k in fields})
        seed = meta["seed"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SceneError(f"{path}: not a generated-room scene.json ({e})") from None
    room = layout(seed, cfg)[0]
    if "room" in gen and room.describe() != gen["room"]:
        raise SceneError(f"{path}: this version of the generator builds a different room for seed {seed}")
    return room
