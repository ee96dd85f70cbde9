"""Atomic file writes (write to a temporary name in the same folder, then rename) and file stamps.

A reader never sees a half-written file, and an interrupted write leaves the old file
(or nothing) in place.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Union

from ..errors import GsplatlocError

PathLike = Union[str, Path]


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``.

    The temporary keeps ``path``'s suffix (``.map.ply.tmp.ply``-style names would
    confuse writers that pick a format by suffix, so it is ``.NAME.tmp<suffix>``).
    On an exception the temporary is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def check_writable(path: PathLike, what: str = "output") -> Path:
    """Fail early, with one line, when ``path`` (a file to be written) cannot be written.

    Creates the parent folder if needed and probes it with a temporary file, so that a
    long run does not fail at its very end. Raises :class:`GsplatlocError`.
    """
    path = Path(path)
    if path.is_dir():
        raise GsplatlocError(f"{path}: {what} is a folder, expected a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.with_name(f".{path.name}.probe")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise GsplatlocError(f"{path}: cannot write the {what} there ({e.strerror or e})") from None
    return path


def file_stamp(path: PathLike) -> list:
    """[name, size, mtime_ns] of a file: what caches compare to tell whether it changed."""
    path = Path(path)
    st = path.stat()
    return [path.name, int(st.st_size), int(st.st_mtime_ns)]
