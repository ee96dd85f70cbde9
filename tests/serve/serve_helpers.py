"""Helpers of the service tests: encoded uploads, pose errors of a response, a held localizer."""
from __future__ import annotations

import io
import struct
import threading
import zlib

import numpy as np

from gsplatloc.geometry import quat_to_rotmat


def encode(img: np.ndarray, fmt: str = "PNG", **kw) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, fmt, **kw)
    return buf.getvalue()


def intrinsics(K) -> str:
    K = np.asarray(K)
    return f"{K[0, 0]:.10g},{K[1, 1]:.10g},{K[0, 2]:.10g},{K[1, 2]:.10g}"


def form(frame_or_img, K=None, fmt="PNG", name=None, **fields):
    """(files, data) of a POST /v1/localize for a scene frame (or an image and K)."""
    if K is None:
        img, K, name = frame_or_img.load_image(), frame_or_img.camera.K, name or frame_or_img.name
    else:
        img = frame_or_img
    data = {"intrinsics": intrinsics(K), **{k: v for k, v in fields.items() if v is not None}}
    mime = "image/png" if fmt == "PNG" else "image/jpeg"
    return {"image": (name or "query.png", encode(img, fmt), mime)}, data


def pose_error(R, t, R_gt, t_gt) -> tuple[float, float]:
    """(camera-centre distance, rotation degrees) of a world-to-camera pose against another."""
    from scipy.spatial.transform import Rotation

    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    C, C_gt = -R.T @ t, -np.asarray(R_gt).T @ np.asarray(t_gt)
    ang = np.degrees(Rotation.from_matrix(R @ np.asarray(R_gt).T).magnitude())
    return float(np.linalg.norm(C - C_gt)), float(ang)


#: frames per loop of the dense trajectory: 6 x an odd number, so that every scene query
#: (6 per loop, at (i + 0.5) / 6) is one of its frames: frame 31 i + 15 is query i
PER_LOOP = 186


def base_localized_queries(localizer, scene, max_m: float = 0.03) -> list:
    """The scene's query frames that ``localizer`` itself (no server) localizes with Base
    within ``max_m`` scene units (``localizer``: a Localizer or a helpers.LocalizeCache)."""
    from helpers import LocalizeCache

    good = []
    for f in scene.queries:
        res = localizer(f, "base") if isinstance(localizer, LocalizeCache) else \
            localizer.localize(f.load_image(), f.camera.K, variant="base")
        if res.localized and pose_error(res.R, res.t, f.R, f.t)[0] < max_m:
            good.append(f)
    return good


def session_walk(scene, good: list):
    """Frames ray-cast along the generated scene's query loop, sampled densely (about 2 cm
    and 2 deg apart), starting at the first of ``good`` queries: ([(image, R, t)] x 6, K,
    jump) where ``jump`` is another of them more than 0.5 m away (None: none is)."""
    import json

    from gsplatloc.synthetic import render_view, room_of_scene
    from gsplatloc.synthetic.generate import trajectory

    seed = json.loads((scene.root / "scene.json").read_text())["seed"]
    room = room_of_scene(scene.root)
    poses = trajectory(room, PER_LOOP, "query", seed)
    first = good[0]
    j = PER_LOOP // 6 * [f.name for f in scene.queries].index(first.name) + PER_LOOP // 12
    assert np.allclose(poses[j][0], first.R, atol=1e-9) and np.allclose(poses[j][1], first.t, atol=1e-9)
    cam = first.camera
    frames = [(render_view(room, *poses[k], cam)[0], *poses[k]) for k in range(j, j + 6)]
    jump = next((f for f in good[1:] if np.linalg.norm(f.center - first.center) > 0.5), None)
    return frames, cam.K, jump


def response_errors(body: dict, R_gt, t_gt) -> tuple[float, float]:
    """:func:`pose_error` of a localize response (whose ``center`` must match its pose)."""
    R = quat_to_rotmat(np.array(body["qvec"]))
    t = np.array(body["tvec"])
    assert np.allclose(-R.T @ t, body["center"], atol=1e-6)
    return pose_error(R, t, R_gt, t_gt)


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height pixels, with almost no data (a
    decompression bomb as far as the header goes)."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + \
        chunk(b"IEND", b"")


class SlowLocalizer:
    """A real localizer whose ``localize`` can be held by clearing ``gate`` (up to 30 s, a
    hang guard); every other attribute is the wrapped localizer's."""

    def __init__(self, loc):
        self._loc = loc
        self.gate = threading.Event()
        self.gate.set()
        self.calls = 0

    def localize(self, *a, **kw):
        self.calls += 1
        self.gate.wait(30)
        return self._loc.localize(*a, **kw)

    def __getattr__(self, name):
        return getattr(self._loc, name)
