"""The generated room's geometry (a box room with furniture-like boxes) and its exact
vectorised ray caster: :func:`render_view` gives RGB and depth at any pose."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..errors import SceneError
from ..data.scene import Camera

from .textures import MIP_LEVELS, TextureSet, _atlas, _Atlas, _sample, texture_set

# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Box:
    """A box resting at height ``z0``, rotated by ``yaw`` (radians) about world z.

    ``center`` (x, y) in metres, ``size`` (sx, sy, sz) full extents along its local axes.
    """

    center: tuple
    size: tuple
    z0: float
    yaw: float
    texture: str

    @property
    def center3(self) -> np.ndarray:
        return np.array([self.center[0], self.center[1], self.z0 + self.size[2] / 2.0])

    @property
    def half(self) -> np.ndarray:
        return np.asarray(self.size, np.float64) / 2.0

    @property
    def rot(self) -> np.ndarray:
        """Local-to-world rotation [3,3]."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def corners(self) -> np.ndarray:
        """[8,3] world corners."""
        sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
        return (sgn * self.half) @ self.rot.T + self.center3

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance [P] from world points [P,3] to the box (0 inside)."""
        local = (np.asarray(points, np.float64) - self.center3) @ self.rot
        return np.linalg.norm(np.maximum(np.abs(local) - self.half, 0.0), axis=1)


@dataclass(frozen=True, eq=False)
class Room:
    """Axis-aligned room [0,sx] x [0,sy] x [0,sz] (z up) with boxes and a face table.

    Faces 0..5: floor, ceiling, wall x=0, wall x=sx, wall y=0, wall y=sy; then six per
    box: -x, +x, -y, +y, -z, +z in the box's own axes. Per face: ``normal`` [F,3]
    (pointing into the free space), ``uv`` [F,2,4] (affine map from a world point to
    level-0 texel coordinates), ``texel`` [F] (metres per texel), ``tex`` [F] (atlas
    index) and ``mult`` [F,3] (shading factor, view-independent).
    """

    size: tuple
    boxes: tuple
    seed: int
    face_names: tuple
    normal: np.ndarray
    uv: np.ndarray
    texel: np.ndarray
    tex: np.ndarray
    mult: np.ndarray
    atlas: _Atlas = field(repr=False)

    @property
    def num_faces(self) -> int:
        return len(self.face_names)

    def textures_used(self) -> list[str]:
        return sorted({self.atlas.keys[i] for i in np.unique(self.tex)})

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance [P] from points [P,3] (inside the room) to the nearest surface."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        d = np.minimum(p, np.asarray(self.size) - p).min(axis=1)
        for b in self.boxes:
            d = np.minimum(d, b.distance(p))
        return d

    def describe(self) -> dict:
        return {
            "size_m": [float(v) for v in self.size],
            "boxes": [
                {"center": [round(float(v), 4) for v in b.center], "size": [round(float(v), 4) for v in b.size],
                 "z0": round(float(b.z0), 4), "yaw_deg": round(math.degrees(b.yaw), 3), "texture": b.texture}
                for b in self.boxes
            ],
            "faces": {name: self.atlas.keys[self.tex[i]] for i, name in enumerate(self.face_names[:6])},
        }


# Furniture layout in fractions of the room (x, y), metres for sizes (sx, sy, sz), yaw in
# degrees; ``on`` stacks a box on another. Jittered per seed. Boxes stand in the band
# between the walls and the camera loop, so the loop never gets near them.
_LAYOUT = (
    dict(c=(0.26, 0.92), s=(1.40, 0.55, 0.85), yaw=0.0),  # sideboard at the north wall
    dict(c=(0.20, 0.925), s=(0.50, 0.40, 0.35), yaw=12.0, on=0),  # a crate on it
    dict(c=(0.87, 0.15), s=(0.80, 0.70, 0.75), yaw=25.0),  # crate in the south-east corner
    dict(c=(0.07, 0.33), s=(0.50, 0.90, 1.60), yaw=-6.0),  # tall shelf at the west wall
    dict(c=(0.92, 0.72), s=(0.60, 1.00, 0.45), yaw=8.0),  # low chest at the east wall
    dict(c=(0.33, 0.10), s=(0.50, 0.50, 0.50), yaw=40.0),  # cube near the south wall
    dict(c=(0.50, 0.50), s=(0.90, 0.60, 0.42), yaw=15.0),  # low table in the middle
)

_LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])


def _shade(n: np.ndarray) -> float:
    """Fixed per-face shading: ambient + a distant light (view-independent)."""
    return float(0.62 + 0.38 * max(0.0, float(np.dot(n, _LIGHT))))


def make_room(seed: int = 0, size: Sequence[float] = (5.0, 4.0, 2.6), furniture: bool = True,
              textures: str = "A") -> Room:
    """The room for ``seed``: jittered furniture, texture placement and assignment.

    ``furniture=False`` leaves the room empty (floor, walls and ceiling only);
    ``textures`` names the photo set (:data:`~gsplatloc.synthetic.textures.TEXTURE_SETS`)."""
    tset = texture_set(textures)
    size = tuple(float(v) for v in size)
    if len(size) != 3 or not all(np.isfinite(size)) or min(size) <= 0:
        raise SceneError(f"room size must be three positive lengths in metres, got {size}")
    if size[0] < 3.0 or size[1] < 2.5 or size[2] < 2.0:
        raise SceneError(f"room {size} too small: need at least 3.0 x 2.5 x 2.0 m for the camera loop")
    rng = np.random.default_rng([int(seed), 1])
    keys = tset.keys
    atlas = _atlas(keys)
    walls = [str(k) for k in rng.permutation(tset.walls)]
    box_tex = [str(k) for k in rng.permutation(tset.boxes)]
    boxes = _place_boxes(rng, size, box_tex)  # always drawn, so the textures below do not depend on furniture
    if not furniture:
        boxes = []
    faces = _Faces(keys)
    faces.add_room(size, walls, tset)
    for bi, b in enumerate(boxes):
        faces.add_box(bi, b)
    uv, texel, mult = _texture_maps(faces, atlas, rng)
    return Room(size, tuple(boxes), int(seed), tuple(faces.names), np.array(faces.normals), uv, texel,
                np.array(faces.texs, np.int64), mult, atlas)


def _place_boxes(rng: np.random.Generator, size: tuple, box_tex: list[str]) -> list[Box]:
    """The _LAYOUT boxes jittered by ``rng`` in a room of ``size`` (sx, sy, sz): inside the
    room 2 cm from the walls, stacked boxes kept on the box below."""
    sx, sy, _ = size
    boxes: list[Box] = []
    for i, spec in enumerate(_LAYOUT):
        bs = np.asarray(spec["s"]) * rng.uniform(0.9, 1.1, 3)
        yaw = math.radians(spec["yaw"] + rng.uniform(-8, 8))
        c = np.array([spec["c"][0] * sx, spec["c"][1] * sy]) + rng.uniform(-0.08, 0.08, 2)
        z0 = 0.0
        if "on" in spec:
            base = boxes[spec["on"]]
            z0 = base.z0 + base.size[2]
            bs[:2] = np.minimum(bs[:2], np.asarray(base.size[:2]) * 0.7)
        # keep the footprint inside the room (2 cm from the walls)
        cs, sn = abs(math.cos(yaw)), abs(math.sin(yaw))
        ex = (bs[0] * cs + bs[1] * sn) / 2 + 0.02
        ey = (bs[0] * sn + bs[1] * cs) / 2 + 0.02
        c = np.clip(c, [ex, ey], [sx - ex, sy - ey])
        if "on" in spec:  # stay on the box below
            base = boxes[spec["on"]]
            lim = (np.asarray(base.size[:2]) - bs[:2]) / 2 * 0.5
            loc = np.clip((c - np.asarray(base.center)) @ base.rot[:2, :2], -lim, lim)
            c = np.asarray(base.center) + base.rot[:2, :2] @ loc
        boxes.append(Box((float(c[0]), float(c[1])), tuple(float(v) for v in bs), float(z0), float(yaw),
                         box_tex[i % len(box_tex)]))
    return boxes


_UP = np.array([0.0, 0.0, 1.0])


def _wall_axes(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) texture axes [3] of a vertical face with normal ``n``: u left to right for a
    viewer facing it, v downwards."""
    au = np.cross(-n, _UP)
    return au / np.linalg.norm(au), -_UP


class _Faces:
    """The face table being built: per face a name, normal [3], origin [3], texture axes
    u, v [3], extent (width, height) in metres and atlas index."""

    def __init__(self, keys: tuple):
        self.keys = keys
        self.names, self.normals, self.origins, self.axes_u, self.axes_v, self.extents, self.texs = \
            [], [], [], [], [], [], []

    def add(self, name, n, o, au, av, ext, key) -> None:
        self.names.append(name)
        self.normals.append(n)
        self.origins.append(o)
        self.axes_u.append(au)
        self.axes_v.append(av)
        self.extents.append(ext)
        self.texs.append(self.keys.index(key))

    def add_room(self, size: tuple, walls: list[str], tset: TextureSet) -> None:
        """Faces 0..5: floor, ceiling (the set's) and the four walls (textures ``walls[0..3]``)."""
        sx, sy, sz = size
        self.add("floor", _UP, np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (sx, sy), tset.floor)
        self.add("ceiling", -_UP, np.array([0, 0, sz]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), (sx, sy),
                 tset.ceiling)
        for name, n, o, length, key in (
            ("wall_x0", np.array([1.0, 0, 0]), np.array([0, 0, sz]), sy, walls[0]),
            ("wall_x1", np.array([-1.0, 0, 0]), np.array([sx, 0, sz]), sy, walls[1]),
            ("wall_y0", np.array([0, 1.0, 0]), np.array([0, 0, sz]), sx, walls[2]),
            ("wall_y1", np.array([0, -1.0, 0]), np.array([0, sy, sz]), sx, walls[3]),
        ):
            au, av = _wall_axes(n)
            self.add(name, n, o, au, av, (length, sz), key)

    def add_box(self, bi: int, b: Box) -> None:
        """The six faces of box ``bi``: -x, +x, -y, +y, -z, +z in its own axes."""
        Rb, h, c3 = b.rot, b.half, b.center3
        for k in range(6):
            ax, sgn = k // 2, (1.0 if k % 2 else -1.0)
            n = Rb[:, ax] * sgn
            o = c3 + n * h[ax]
            if ax == 2:
                au, av = Rb[:, 0], Rb[:, 1] * (-sgn)
                ext = (b.size[0], b.size[1])
            else:
                au, av = _wall_axes(n)
                ext = (b.size[1 - ax], b.size[2])
            self.add(f"box{bi}_{'-+'[k % 2]}{'xyz'[ax]}", n, o, au, av, ext, b.texture)


def _texture_maps(faces: _Faces, atlas: _Atlas, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texture placement per face, drawn from ``rng``: uv [F,2,4] (world point -> level-0
    texel), texel [F] (metres per texel), mult [F,3] (shading)."""
    F = len(faces.names)
    uv = np.zeros((F, 2, 4))
    texel = np.zeros(F)
    mult = np.zeros((F, 3))
    for f in range(F):
        tw, th = atlas.base_size[faces.texs[f]]
        ew, eh = faces.extents[f]
        if f < 2:  # floor, ceiling: 1.6 copies across (one mirrored period > the face)
            tx = max(ew / tw, eh / th) / 1.6 * rng.uniform(1.0, 1.1)
            off = rng.uniform(0, 2, 2) * np.array([tw, th])
        elif f < 6:  # walls: the photo upright over the full height, ~1.6 copies across
            tx = max(ew / (1.6 * tw), eh / th) * rng.uniform(1.0, 1.1)
            off = np.array([rng.uniform(0, 2 * tw), rng.uniform(0, th - eh / tx)])
        else:  # box faces: (part of) one photo, upright, never mirrored
            tx = max(ew / tw, eh / th) * rng.uniform(1.0, 1.2)
            # (the face's origin is its centre)
            off = np.array([rng.uniform(0, tw - ew / tx), rng.uniform(0, th - eh / tx)])
            off += np.array([ew, eh]) / (2 * tx)
        for r, a in enumerate((faces.axes_u[f], faces.axes_v[f])):
            uv[f, r, :3] = a / tx
            uv[f, r, 3] = off[r] - np.dot(faces.origins[f], a) / tx
        texel[f] = tx
        mult[f] = _shade(faces.normals[f])
    return uv, texel, mult


def _hit_box(bi: int, b: Box, C: np.ndarray, D: tuple, best_t: np.ndarray, best_f: np.ndarray) -> None:
    """Slab test of rays C + s D (D a tuple of 3 same-shape float32 arrays) against box
    ``b``; updates best_t / best_f in place where the box is nearer."""
    Rb = b.rot
    o = (C - b.center3) @ Rb  # camera centre in box coordinates
    c, s = np.float32(Rb[0, 0]), np.float32(Rb[1, 0])
    dl = (c * D[0] + s * D[1], c * D[1] - s * D[0], D[2])
    h = b.half
    tn = tf = None
    tmins = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for ax in range(3):
            inv = np.float32(1.0) / dl[ax]
            t1 = (np.float32(-h[ax] - o[ax])) * inv
            t2 = (np.float32(h[ax] - o[ax])) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            tmins.append(lo)
            tn = lo if tn is None else np.maximum(tn, lo)
            tf = hi if tf is None else np.minimum(tf, hi)
        hit = (tn <= tf) & (tn > 1e-6) & (tn < best_t)
    if not hit.any():
        return
    # the entry face: the slab whose near plane is the last one crossed
    m0, m1, m2 = (lo[hit] for lo in tmins)
    ax = np.where(m0 >= np.maximum(m1, m2), 0, np.where(m1 >= m2, 1, 2))
    dax = np.choose(ax, [d[hit] for d in dl])
    best_t[hit] = tn[hit]
    best_f[hit] = 6 + 6 * bi + 2 * ax + (dax < 0)


def _cast(room: Room, C: np.ndarray, D: tuple, region=None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays from C [3] along D (3 float32 arrays, any shape).

    Returns (t, face): the ray parameter (the camera Z when D has camera z = 1) and the
    face index. ``region(box) -> index`` may restrict each box test to a sub-array
    (a slice of the ray grid) that contains every ray that can hit it.
    """
    sz = np.asarray(room.size)
    ts = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for ax in range(3):
            inv = np.float32(1.0) / D[ax]
            # exit through the far wall of this axis: of the two plane distances one is
            # positive (ahead), the other negative; +-0.0 directions give +inf
            ts.append(np.maximum(np.float32(sz[ax] - C[ax]) * inv, np.float32(-C[ax]) * inv))
    m12 = np.minimum(ts[1], ts[2])
    best_t = np.minimum(ts[0], m12)
    axis = np.where(ts[0] <= m12, 0, np.where(ts[1] <= ts[2], 1, 2))
    positive = np.choose(axis, D) > 0  # exits through the far (+) wall of that axis
    # faces: x -> 2 (x = 0) / 3 (x = sx), y -> 4 / 5, z -> 0 (floor) / 1 (ceiling)
    best_f = np.array([2, 3, 4, 5, 0, 1], np.int64).take(2 * axis + positive)
    for bi, b in enumerate(room.boxes):
        idx = region(b) if region is not None else Ellipsis
        if idx is None:
            continue
        _hit_box(bi, b, C, tuple(d[idx] for d in D), best_t[idx], best_f[idx])
    return best_t, best_f


def _shade_hits(room: Room, C: np.ndarray, D: tuple, t: np.ndarray, face: np.ndarray,
                focal: float, footprint_scale: float = 1.0) -> np.ndarray:
    """Colour [M,3] float32 of flat hits C + t D (D camera-z-normalised, so t = camera Z)."""
    uv = room.uv.astype(np.float32)
    nrm = room.normal.astype(np.float32)
    Cf = np.asarray(C, np.float32)

    def lin(coef):  # per-pixel coef[face] . D  for a per-face 3-vector table
        return coef[:, 0].take(face) * D[0] + coef[:, 1].take(face) * D[1] + coef[:, 2].take(face) * D[2]

    # texel coordinates: (A C + b)[face] + t (A D)
    u = (uv[:, 0, :3] @ Cf + uv[:, 0, 3]).take(face) + t * lin(uv[:, 0, :3])
    v = (uv[:, 1, :3] @ Cf + uv[:, 1, 3]).take(face) + t * lin(uv[:, 1, :3])
    ndot = np.abs(lin(nrm))
    # pixel footprint on the surface, sqrt(area): Z/f * sqrt(cos(ray, axis) / cos(ray, n)),
    # which with camera-z-normalised D is Z / (f sqrt|n.D|); in texels of the face
    k = (np.float32(footprint_scale / focal) / room.texel.astype(np.float32)).take(face)
    rho = t * k / np.sqrt(np.maximum(ndot, np.float32(1e-6)))
    lod = np.clip(np.log2(np.maximum(rho, np.float32(1e-6))), 0, np.float32(MIP_LEVELS - 1 - 1e-3))
    col = _sample(room.atlas, room.tex.take(face), lod, u, v)
    col *= room.mult.astype(np.float32)[face]
    return col


def _camera_rays(R: np.ndarray, cam: Camera, us: np.ndarray, vs: np.ndarray) -> tuple:
    """World ray directions (camera z = 1) through image points (us, vs) (any shape)."""
    xc = ((us - cam.cx) / cam.fx).astype(np.float32)
    yc = ((vs - cam.cy) / cam.fy).astype(np.float32)
    Rt = np.asarray(R, np.float64).T.astype(np.float32)  # columns: camera axes in world
    return tuple(Rt[k, 0] * xc + Rt[k, 1] * yc + Rt[k, 2] for k in range(3))


def render_view(room: Room, R: np.ndarray, t: np.ndarray, camera: Camera, edge_samples: int = 3,
                return_faces: bool = False):
    """Ray-cast ``room`` from the world-to-camera pose (R [3,3], t [3]).

    Returns (rgb uint8 [H,W,3], depth float32 [H,W]): depth is the camera-space Z of the
    surface hit by the ray through the pixel centre (u+0.5, v+0.5); colour is the
    texture at that point (mip-filtered to the pixel footprint), averaged over
    ``edge_samples`` x ``edge_samples`` sub-pixel rays where the pixel straddles a face
    boundary. With ``return_faces`` also the face index [H,W] and the edge mask [H,W].
    The camera must be inside the room and outside the boxes.
    """
    R = np.asarray(R, np.float64)
    C = -R.T @ np.asarray(t, np.float64).reshape(3)
    W, H = camera.width, camera.height
    us = np.arange(W, dtype=np.float64)[None, :] + 0.5
    vs = np.arange(H, dtype=np.float64)[:, None] + 0.5
    D = _camera_rays(R, camera, np.broadcast_to(us, (H, W)), np.broadcast_to(vs, (H, W)))

    def region(b: Box):
        xc = (b.corners() - C) @ R.T  # camera frame
        if np.all(xc[:, 2] <= 0):
            return None
        if np.any(xc[:, 2] < 1e-3):
            return Ellipsis
        pu = camera.fx * xc[:, 0] / xc[:, 2] + camera.cx
        pv = camera.fy * xc[:, 1] / xc[:, 2] + camera.cy
        u0, u1 = int(max(0, math.floor(pu.min() - 1))), int(min(W, math.ceil(pu.max() + 1)))
        v0, v1 = int(max(0, math.floor(pv.min() - 1))), int(min(H, math.ceil(pv.max() + 1)))
        if u0 >= u1 or v0 >= v1:
            return None
        return (slice(v0, v1), slice(u0, u1))

    depth, face = _cast(room, C, D, region)
    focal = math.sqrt(camera.fx * camera.fy)
    rgb = _shade_hits(room, C, tuple(d.reshape(-1) for d in D), depth.reshape(-1), face.reshape(-1), focal)
    rgb = rgb.reshape(H, W, 3)

    # anti-aliasing of geometric edges: pixels whose 3x3 neighbourhood has another face
    fpad = np.pad(face, 1, mode="edge")
    edge = np.zeros((H, W), bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy != 1 or dx != 1:
                edge |= fpad[dy:dy + H, dx:dx + W] != face
    ss = int(edge_samples)
    if ss > 1 and edge.any():
        ev, eu = np.nonzero(edge)
        offs = (np.arange(ss) + 0.5) / ss
        su = (eu[:, None, None] + offs[None, None, :]).astype(np.float64)
        sv = (ev[:, None, None] + offs[None, :, None]).astype(np.float64)
        su, sv = np.broadcast_arrays(su, sv)
        Ds = _camera_rays(R, camera, su.reshape(-1), sv.reshape(-1))
        ts, fs = _cast(room, C, Ds)
        cs = _shade_hits(room, C, Ds, ts, fs, focal, footprint_scale=1.0 / ss)
        rgb[ev, eu] = cs.reshape(-1, ss * ss, 3).mean(axis=1)
    rgb8 = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    if return_faces:
        return rgb8, depth, face, edge
    return rgb8, depth


