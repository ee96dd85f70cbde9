"""What the viewer knows about queries and estimates: their records, colours, scene-node
keys and the panel's text of one estimate. Plain numpy."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

MAPPING_COLOR = (150, 150, 150)
GT_COLOR = (40, 90, 255)
FAILED_COLOR = (230, 20, 20)
VARIANT_COLORS = {"coarse": (255, 140, 0), "base": (220, 0, 220), "fine": (0, 190, 190), "live": (255, 200, 0)}
# colours of further variants, in turn
EXTRA_COLORS = [(120, 60, 200), (0, 140, 70), (200, 100, 60), (60, 60, 60)]
# the dropdowns' empty choice
NONE = "(none)"
# a focal length of 0.8 x the longer side: about 64 degrees of horizontal field of view
GUESSED_FOCAL = 0.8


@dataclass
class Query:
    """A query the viewer knows: ground truth (``R``, ``t``; None for a live query not in
    the scene), intrinsics (``K``, ``width``, ``height``) and where its image comes from."""

    name: str
    key: str
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    K: Optional[np.ndarray] = None
    width: int = 0
    height: int = 0
    frame: Any = None
    image: Optional[np.ndarray] = None


@dataclass
class Estimate:
    """One variant's outcome for one query (world-to-camera ``R``, ``t``; None when not
    localized) and its numbers; errors in cm (scene units x 100) and degrees."""

    name: str
    variant: str
    localized: bool
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    translation_cm: float = math.nan
    rotation_deg: float = math.nan
    num_inliers: Optional[int] = None
    time_s: Optional[float] = None
    reason: str = ""
    extra: dict = field(default_factory=dict)


def safe_key(name: str) -> str:
    """``name`` with the characters a scene-node path cannot hold replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "_"


def variant_color(variant: str, num_variants: int) -> tuple[int, int, int]:
    """The frusta's colour of ``variant`` (the ``num_variants``-th one shown)."""
    return VARIANT_COLORS.get(variant) or EXTRA_COLORS[num_variants % len(EXTRA_COLORS)]


def live_intrinsics(K: Optional[np.ndarray], image: Optional[np.ndarray],
                    ref: Optional[Query]) -> tuple[np.ndarray, int, int]:
    """(K [3,3], width, height) of a query not in the scene: ``K`` with the image's size
    (or twice its principal point); else the reference query's; else a guess from the image."""
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if image is not None:
            h, w = np.asarray(image).shape[:2]
            return K, int(w), int(h)
        return K, int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))
    if ref is not None and ref.K is not None:
        return np.asarray(ref.K, dtype=np.float64), ref.width, ref.height
    if image is not None:
        h, w = np.asarray(image).shape[:2]
        f = GUESSED_FOCAL * max(w, h)
        return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), int(w), int(h)
    return np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]]), 640, 480


def estimate_info(name: str, variant: str, est: Optional[Estimate], rendered: bool) -> dict:
    """The numbers the panel shows (``Viewer.select_query``'s return value)."""
    return {"name": name, "variant": variant, "localized": None if est is None else est.localized,
            "translation_cm": None if est is None else est.translation_cm,
            "rotation_deg": None if est is None else est.rotation_deg,
            "num_inliers": None if est is None else est.num_inliers,
            "time_s": None if est is None else est.time_s, "reason": "" if est is None else est.reason,
            "rendered": rendered}


def _num(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return "inf" if isinstance(v, float) and math.isinf(v) else format(v, fmt)


def info_markdown(info: dict) -> str:
    """The panel's markdown of :func:`estimate_info`'s numbers."""
    lines = [f"**{info['name']}** ({info['variant']})"]
    if info["localized"] is None:
        lines.append("no estimate")
    else:
        lines.append("localized" if info["localized"] else "**not localized**")
        lines.append(f"error {_num(info['translation_cm'], '.2f')} cm / {_num(info['rotation_deg'], '.3f')} deg")
        lines.append(f"inliers {_num(info['num_inliers'], 'd')}, time {_num(info['time_s'], '.3f')} s")
        if info["reason"]:
            lines.append(f"reason: {info['reason']}")
    return "  \n".join(lines)
