"""A batch of queries, the way ``gsplatloc localize`` runs it in one process or on Ray.

:func:`localize_query` localizes one query with its load errors isolated (a bad image
is a failed result with its reason, never an exception); :func:`write_poses` writes
``POSES.txt`` and ``POSES.unlocalized.txt``, :func:`write_confidences` ``POSES.confidence.txt``
(docs/formats.md#poses-files);
:func:`read_pose_lines` reads back what a previous run wrote.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from ..errors import GsplatlocError
from ..util import atomic_write_text
from .result import STAGES, LocalizationResult

UNLOCALIZED_HEADER = "# queries that were NOT localized: name reason\n"


def failed_result(name: str, reason: str) -> LocalizationResult:
    """A not-localized result for a query that could not be run (unreadable image, ...)."""
    return LocalizationResult(name, False, None, None, 0, {k: 0.0 for k in STAGES}, {"reason": reason}, reason)


def localize_query(localizer, name: str, load: Callable[[], np.ndarray], get_K: Callable[[], np.ndarray],
                   variant: str) -> LocalizationResult:
    """One query: its image from ``load()`` [H,W,3], its K [3,3] from ``get_K()``; a
    :class:`GsplatlocError` on the way becomes a failed result with its message."""
    try:
        img = load()
        K = get_K()
        return localizer.localize(img, K, variant=variant, name=name)
    except GsplatlocError as e:
        return failed_result(name, str(e))


def unlocalized_path(out: Path) -> Path:
    """``POSES.unlocalized.txt`` beside ``POSES.txt``."""
    out = Path(out)
    return out.with_name(out.stem + ".unlocalized.txt")


def split_results(results: Sequence[LocalizationResult]) -> tuple[list[str], list[tuple[str, str]]]:
    """(pose lines of the localized, (name, reason) of the others), in the given order."""
    lines, failed = [], []
    for r in results:
        if r.localized:
            lines.append(r.pose_line())
        else:
            failed.append((r.name, " ".join((r.reason or "not localized").split())))
    return lines, failed


def write_poses(out: Path, lines: Sequence[str], failed: Sequence[tuple[str, str]]) -> Optional[Path]:
    """Write ``out`` (one ``name qw qx qy qz tx ty tz`` line each) and, when some failed,
    the unlocalized list beside it (removed when none failed); returns that list's path or None."""
    out = Path(out)
    fail_path = unlocalized_path(out)
    atomic_write_text(out, "".join(f"{ln}\n" for ln in lines))
    if failed:
        atomic_write_text(fail_path, UNLOCALIZED_HEADER + "".join(f"{n} {r}\n" for n, r in failed))
        return fail_path
    if fail_path.exists():
        fail_path.unlink()
    return None


def confidence_path(out: Path) -> Path:
    """``POSES.confidence.txt`` beside ``POSES.txt``."""
    out = Path(out)
    return out.with_name(out.stem + ".confidence.txt")


def write_confidences(out: Path, results: Sequence[LocalizationResult], keep_existing: bool = False) -> Path:
    """Write ``name confidence`` per result (localized or not) beside ``out``; with
    ``keep_existing`` the lines of an earlier run's other queries stay. Returns the path."""
    path = confidence_path(out)
    conf = {}
    if keep_existing and path.is_file():
        for line in path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2 and not parts[0].startswith("#"):
                conf[parts[0]] = parts[1]
    conf.update({r.name: f"{float(r.confidence):.4f}" for r in results})
    atomic_write_text(path, "".join(f"{n} {c}\n" for n, c in conf.items()))
    return path


def read_pose_lines(out: Path) -> dict[str, str]:
    """{name: its line} of a poses file a previous run wrote ({} when there is none)."""
    out = Path(out)
    if not out.is_file():
        return {}
    done = {}
    for line in out.read_text().splitlines():
        parts = line.split()
        if len(parts) == 8 and not parts[0].startswith("#"):
            done[parts[0]] = line.strip()
    return done
