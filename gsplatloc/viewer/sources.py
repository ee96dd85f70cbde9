"""Where the viewer's estimates come from: the ``--poses`` arguments resolved to
(variant, file) pairs, and the entries those files and a report give. Plain numpy."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from ..errors import GsplatlocError
from .poses import read_poses_file, read_unlocalized, split_poses_arg, unlocalized_path


class FileEntry(NamedTuple):
    """One query's outcome in a poses file or report: world-to-camera ``R``, ``t`` (None
    without a pose), whether it was ``localized``, its report numbers and failure reason."""

    name: str
    variant: str
    R: Optional[np.ndarray]
    t: Optional[np.ndarray]
    localized: bool
    numbers: dict
    reason: str


def pose_sources(poses, report: Mapping[str, dict]) -> list[tuple[str, Path]]:
    """(variant, path) of each poses file: ``poses`` is a path, a list of paths or
    ``VARIANT=PATH`` strings, or a {variant: path} dict. A path without a variant takes
    the report's one variant, else the file's stem. Every file must exist."""
    if poses is None:
        return []
    if isinstance(poses, Mapping):
        items = [(str(v), Path(p)) for v, p in poses.items()]
    else:
        items = []
        for p in [poses] if isinstance(poses, (str, Path)) else list(poses):
            v, path = split_poses_arg(p) if isinstance(p, str) else (None, Path(p))
            if v is None:
                v = next(iter(report)) if len(report) == 1 else path.stem
            items.append((v, path))
    for _, p in items:
        if not p.is_file():
            raise GsplatlocError(f"{p}: poses file not found")
    return items


def file_entries(sources: Sequence[tuple[str, Path]], report: Mapping[str, dict],
                 names: Sequence[str]) -> Iterator[FileEntry]:
    """The entries of each poses file (every scene query in ``names`` and every pose in
    the file; a query without a pose is unlocalized, with the reason its
    ``.unlocalized.txt`` or the report gives), then those of the report's variants
    without a poses file (numbers and failures: a report holds no poses)."""
    for variant, path in sources:
        poses = read_poses_file(path)
        failed = read_unlocalized(unlocalized_path(path))
        numbers = report.get(variant, {})
        for name in dict.fromkeys(list(names) + list(poses)):
            num = numbers.get(name, {})
            if name in poses:
                R, t = poses[name]
                yield FileEntry(name, variant, R, t, True, num, "")
            else:
                reason = failed.get(name) or num.get("reason") or f"not in {path.name}"
                yield FileEntry(name, variant, None, None, False, num, reason)
    sourced = {v for v, _ in sources}
    for variant, numbers in report.items():
        if variant in sourced:
            continue
        for name, num in numbers.items():
            yield FileEntry(name, variant, None, None, bool(num.get("localized", False)), num, num.get("reason", ""))
