"""Face textures of the generated room: scikit-image's sample photos (shipped in its
wheel, never downloaded) in one mip-mapped atlas, sampled trilinearly."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..errors import SceneError


# --------------------------------------------------------------------------- textures

# (key, file inside skimage/data, tint or None (colour photo), credit). Only CC0 /
# public-domain images that the wheel itself contains (no pooch download).
TEXTURES: dict[str, tuple[str, Optional[tuple[float, float, float]], str]] = {
    "astronaut": ("astronaut.png", None, "NASA, public domain"),
    "coffee": ("coffee.png", None, "Rachel Michetti, CC0"),
    "chelsea": ("chelsea.png", None, "Stefan van der Walt, CC0"),
    "rocket": ("rocket.jpg", None, "SpaceX, public domain"),
    "gravel": ("gravel.png", (0.86, 0.74, 0.58), "CC0Textures Gravel04, CC0"),
    "camera": ("camera.png", (0.95, 0.97, 1.0), "Lav Varshney, CC0"),
    "brick": ("brick.png", (0.92, 0.52, 0.40), "CC0Textures Bricks25, CC0"),
    "grass": ("grass.png", (0.50, 0.82, 0.38), "CC0Textures, CC0"),
    "coins": ("coins.png", (1.0, 0.84, 0.50), "Walters Art Museum, no known copyright restrictions"),
    "ihc": ("ihc.png", None, "Immunohistochemistry sample, no known copyright restrictions"),
    "retina": ("retina.jpg", None, "Hakan Ozgur / Wikimedia, CC0"),
    "text": ("text.png", (0.78, 0.86, 1.0), "public domain"),
    "hubble": ("hubble_deep_field.jpg", None, "NASA, public domain"),
}
WALL_TEXTURES = ("astronaut", "coffee", "chelsea", "rocket")
BOX_TEXTURES = ("brick", "grass", "coins", "ihc", "retina", "text", "hubble")
FLOOR_TEXTURE = "gravel"
CEILING_TEXTURE = "camera"

# The second set: other photos of the wheel (none of TEXTURES), each tinted and turned in
# several ways, so that a room of set "B" shares no surface with a room of set "A".
TEXTURES_B: dict[str, tuple[str, Optional[tuple[float, float, float]], str]] = {
    "cell": ("cell.png", (0.80, 0.92, 0.70), "cell, CC0"),
    "cell_rose": ("cell.png", (1.0, 0.72, 0.78), "cell, CC0"),
    "cell_sand": ("cell.png", (0.95, 0.86, 0.62), "cell, CC0"),
    "clock": ("clock_motion.png", (0.96, 0.86, 0.70), "Stefan van der Walt, public domain"),
    "clock_blue": ("clock_motion.png", (0.70, 0.80, 1.0), "Stefan van der Walt, public domain"),
    "clock_green": ("clock_motion.png", (0.66, 0.92, 0.74), "Stefan van der Walt, public domain"),
    "microaneurysms": ("microaneurysms.png", (1.0, 0.80, 0.56), "Andreas Maier, CC0"),
    "microaneurysms_cyan": ("microaneurysms.png", (0.62, 0.92, 0.96), "Andreas Maier, CC0"),
    "microaneurysms_grey": ("microaneurysms.png", (0.92, 0.92, 0.92), "Andreas Maier, CC0"),
}
#: copies per side of a set-B texture's mosaic
MOSAIC_TILES = 3
#: how a TEXTURES_B photo is turned (np.rot90 quarter turns, then a left-right mirror)
_TURNS = {"cell_rose": (1, False), "cell_sand": (2, True), "clock_blue": (1, True), "clock_green": (3, False),
          "microaneurysms_cyan": (1, False), "microaneurysms_grey": (2, True)}


@dataclass(frozen=True)
class TextureSet:
    """The photos of one texture set: ``keys`` in atlas order, the walls' (four), the
    boxes', the floor's and the ceiling's."""

    keys: tuple
    walls: tuple
    boxes: tuple
    floor: str
    ceiling: str


#: the generator's texture sets; "A" is the default room's, "B" shares no photo with it
TEXTURE_SETS = {
    "A": TextureSet(tuple(TEXTURES), WALL_TEXTURES, BOX_TEXTURES, FLOOR_TEXTURE, CEILING_TEXTURE),
    "B": TextureSet(tuple(TEXTURES_B), ("cell", "clock", "microaneurysms", "cell_rose"),
                    ("clock_blue", "microaneurysms_cyan", "cell_sand"), "clock_green", "microaneurysms_grey"),
}


def texture_set(name: str) -> TextureSet:
    """The :data:`TEXTURE_SETS` entry ``name`` (a clear error for an unknown one)."""
    if name not in TEXTURE_SETS:
        raise SceneError(f"unknown texture set {name!r} (expected one of {', '.join(TEXTURE_SETS)})")
    return TEXTURE_SETS[name]


def texture_credit(key: str) -> str:
    """The credit line of texture ``key`` of any set."""
    return {**TEXTURES, **TEXTURES_B}[key][2]

MIP_LEVELS = 6  # texture sides are multiples of 2**(MIP_LEVELS-1): exact 2x2 box halving
_MAX_SIDE = 640
_LEVEL_SCALE = (0.5 ** np.arange(MIP_LEVELS)).astype(np.float32)


def skimage_data_dir() -> Path:
    try:
        import skimage.data
    except ImportError as e:  # pragma: no cover - a dependency of the package
        raise SceneError(f"the generated room needs scikit-image ({e})") from None
    return Path(skimage.data.__file__).parent


def _prepare_texture(key: str) -> np.ndarray:
    """RGB uint8 texture, sides multiples of 2**(MIP_LEVELS-1), at most _MAX_SIDE."""
    fname, tint, _ = TEXTURES[key] if key in TEXTURES else TEXTURES_B[key]
    path = skimage_data_dir() / fname
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SceneError(f"{path}: scikit-image sample image missing from the installed wheel")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if key in TEXTURES_B:
        k, mirror = _TURNS.get(key, (0, False))
        img = _mosaic(np.ascontiguousarray(np.rot90(img, k)[:, ::-1] if mirror else np.rot90(img, k)))
    if key == "retina":  # the fundus is a disc on black: keep the inscribed square
        h, w = img.shape[:2]
        s = int(min(h, w) / math.sqrt(2) * 0.95)
        y0, x0 = (h - s) // 2, (w - s) // 2
        img = img[y0:y0 + s, x0:x0 + s]
    h, w = img.shape[:2]
    q = 2 ** (MIP_LEVELS - 1)
    s = min(1.0, _MAX_SIDE / max(h, w))
    nh, nw = max(q, int(round(h * s / q)) * q), max(q, int(round(w * s / q)) * q)
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    if tint is not None:
        grey = img.astype(np.float32).mean(axis=2, keepdims=True)
        img = np.clip(grey * np.array(tint, np.float32), 0, 255).round().astype(np.uint8)
    return img


def _mosaic(img: np.ndarray, n: int = MOSAIC_TILES) -> np.ndarray:
    """A set-B texture from a (smooth, grey) photo [h,w,3]: its square centre with local
    contrast brought out (CLAHE), as an n x n mosaic of differently turned copies, so that
    a face carries detail at the scale the keypoints need."""
    h, w = img.shape[:2]
    s = min(h, w)
    sq = img[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s, 0]
    sq = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4)).apply(np.ascontiguousarray(sq))
    rows = []
    for i in range(n):
        row = []
        for j in range(n):
            tile = np.rot90(sq, (3 * i + 5 * j) % 4)
            row.append(tile[:, ::-1] if (i + j) % 3 == 0 else tile)
        rows.append(np.concatenate(row, axis=1))
    grid = np.concatenate(rows, axis=0)
    return np.repeat(np.ascontiguousarray(grid)[:, :, None], 3, axis=2)


@dataclass(frozen=True, eq=False)
class _Atlas:
    """Every texture's mip pyramid (uint8 RGB, exact 2x2 box halving) packed into one
    image, each level with a 1-texel replicated border (clamp-to-edge for bilinear).

    Per key ``texture * MIP_LEVELS + level``: ``scale`` (level-0 texels -> level texels)
    and ``ox``, ``oy`` (where the level's texel (0, 0) centre sits in the atlas, OpenCV
    convention), so one ``cv2.remap`` samples any texture at any level."""

    keys: tuple
    image: np.ndarray  # [H, W, 3] uint8
    base_size: np.ndarray  # [T, 2] (width, height) of level 0
    scale: np.ndarray  # [T*L] float32
    ox: np.ndarray  # [T*L] float32
    oy: np.ndarray  # [T*L] float32
    base_w: np.ndarray  # [T] float32
    base_h: np.ndarray  # [T] float32


_ATLAS_WIDTH = 2048


@functools.lru_cache(maxsize=4)
def _atlas(keys: tuple) -> _Atlas:
    rects, base = [], []  # (padded image, key)
    for ti, key in enumerate(keys):
        lev = _prepare_texture(key)
        base.append((lev.shape[1], lev.shape[0]))
        for lvl in range(MIP_LEVELS):
            if lvl:
                lev = cv2.resize(lev, (lev.shape[1] // 2, lev.shape[0] // 2), interpolation=cv2.INTER_AREA)
            rects.append((cv2.copyMakeBorder(lev, 1, 1, 1, 1, cv2.BORDER_REPLICATE), ti * MIP_LEVELS + lvl))
    # shelf packing, tallest first
    rects.sort(key=lambda r: (-r[0].shape[0], r[1]))
    pos, x, y, shelf = {}, 0, 0, 0
    for im, k in rects:
        h, w = im.shape[:2]
        if x + w > _ATLAS_WIDTH:
            x, y, shelf = 0, y + shelf, 0
        pos[k] = (x, y)
        x += w
        shelf = max(shelf, h)
    image = np.zeros((y + shelf, _ATLAS_WIDTH, 3), np.uint8)
    n = len(keys) * MIP_LEVELS
    ox, oy = np.zeros(n, np.float32), np.zeros(n, np.float32)
    for im, k in rects:
        px, py = pos[k]
        image[py:py + im.shape[0], px:px + im.shape[1]] = im
        ox[k], oy[k] = px + 1, py + 1
    image.setflags(write=False)
    base = np.array(base, np.int64)
    return _Atlas(tuple(keys), image, base, np.tile(_LEVEL_SCALE, len(keys)), ox, oy,
                  base[:, 0].astype(np.float32), base[:, 1].astype(np.float32))


def _fold(u: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Mirrored repeat of a continuous coordinate: a triangle wave into [0, n].

    Exact for the mirrored texture, bilinear included: with clamp-to-edge lookups at
    0 and n the reflection repeats the edge texel, as a mirrored tiling does."""
    p = 2 * n
    r = u - np.floor(u * (1 / p)) * p  # u mod 2n (np.mod is slower)
    return n - np.abs(r - n)


def _remap_flat(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of img [h,w,3] at OpenCV points (x, y) [M] -> uint8 [M,3]."""
    m = x.size
    cols = 1024  # remap wants both map sides below 32767
    rows = -(-m // cols)
    pad = rows * cols - m
    if pad:
        x = np.concatenate([x, np.zeros(pad, np.float32)])
        y = np.concatenate([y, np.zeros(pad, np.float32)])
    res = cv2.remap(img, x.reshape(rows, cols), y.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return res.reshape(-1, 3)[:m]


def _sample(atlas: _Atlas, tex: np.ndarray, lod: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Trilinear lookup in mirrored-repeat textures: tex [M] texture index, lod [M] level
    of detail (>= 0), (u, v) [M] level-0 texel coordinates (continuous, texel centres at
    i + 0.5). Returns RGB float32 [M,3]: two bilinear atlas lookups (levels l and l+1)
    blended by the fractional level."""
    u = _fold(u, atlas.base_w.take(tex))
    v = _fold(v, atlas.base_h.take(tex))
    l0 = lod.astype(np.int32)
    key0 = tex.astype(np.int32) * MIP_LEVELS + l0
    key1 = key0 + (l0 < MIP_LEVELS - 1)
    cs = []
    for key in (key0, key1):
        sc = atlas.scale.take(key)
        cs.append(_remap_flat(atlas.image, u * sc + (atlas.ox.take(key) - 0.5),
                              v * sc + (atlas.oy.take(key) - 0.5)))
    out = np.subtract(cs[1], cs[0], dtype=np.float32)
    out *= (lod - l0)[:, None]
    out += cs[0]
    return out


