"""Which images structure from motion matches: the ``auto`` matcher choice (exhaustive or
sequential) and the sequential pair list with loop pairs (see :mod:`gsplatloc.sfm.pipeline`,
step 3)."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Literal, Sequence, get_args

import numpy as np

from ..errors import SceneError

SEQUENTIAL_MIN_IMAGES = 40
Matcher = Literal["auto", "exhaustive", "sequential"]
MATCHERS: tuple[str, ...] = get_args(Matcher)

__all__ = ["MATCHERS", "Matcher", "SEQUENTIAL_MIN_IMAGES", "is_numbered_sequence", "choose_matcher",
           "sequential_pairs"]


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
