"""The ``images`` scene format: a plain folder of photos, posed by structure from motion.

    PHOTOS/<name>.jpg|png|...   only image files (hidden files are ignored)
    PHOTOS/test.txt             optional: query image names, one per line

``gsplatloc build-map PHOTOS --out MAP [--query-every K]`` reads such a folder: the
first read runs :func:`gsplatloc.sfm.pipeline.run_sfm` (imported on use: sfm builds on
this package) into a cache folder *next to* the photos (never inside them),
``PHOTOS/../.<PHOTOS name>.gsplatloc-sfm/``:

    scene/   the canonical scene (docs/formats.md), read with the colmap reader
    work/    SfM database and raw model

Later reads reuse ``scene/`` when it was made from the same images (names, sizes,
modification times) with the same options; with other query options only the query
split and the mapping-only re-triangulation run again (``work/`` keeps the SfM model).
When the photos' parent folder is not writable the cache goes to
``$XDG_CACHE_HOME/gsplatloc/sfm/`` (default ``~/.cache``) instead.

Queries: ``query_every=K`` (the CLI's ``--query-every``) holds every K-th registered
image out; otherwise ``test.txt`` in the folder names the queries. With neither, an up
to date cached scene is read with the split it was made with (so ``gsplatloc evaluate
MAP PHOTOS`` sees the queries that ``build-map PHOTOS --query-every K`` held out), and
a fresh run has no queries. Detection comes last in the registry: any folder another format claims is read
by that format.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Optional

from ...errors import SceneError
from ...util import file_stamp, write_json
from ..imageio import IMAGE_EXTENSIONS, list_images
from ..scene import Scene
from .common import UNDISTORT_MODES, UndistortMode, check_choice, read_name_list

log = logging.getLogger(__name__)

ALLOWED_EXTRA = ("test.txt",)  # non-image files the folder may hold


def detect(path: Path) -> bool:
    """A folder whose visible entries are image files (at least one), plus an optional test.txt."""
    path = Path(path)
    if not path.is_dir():
        return False
    n_img = 0
    for p in path.iterdir():
        if p.name.startswith("."):
            continue
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
            n_img += 1
        elif not (p.is_file() and p.name in ALLOWED_EXTRA):
            return False
    return n_img > 0


def cache_dir(path: Path) -> Path:
    """Where the SfM result of the photo folder ``path`` is cached."""
    path = Path(path).resolve()
    parent = path.parent
    if os.access(parent, os.W_OK):
        return parent / f".{path.name}.gsplatloc-sfm"
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "gsplatloc" / "sfm"
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:12]
    return base / f"{path.name}-{digest}"


def _read_queries(path: Path) -> Optional[list[str]]:
    """The names ``path/test.txt`` lists (None when there is no test.txt)."""
    tl = path / "test.txt"
    return [n for _, n in read_name_list(tl)] if tl.is_file() else None


def read(
    path: Path,
    query_every: Optional[int] = None,
    matcher: str = "auto",
    sfm_max_side: Optional[int] = None,
    progress: bool = True,
    test_every: Optional[int] = None,
    undistort: UndistortMode = "crop",
) -> Scene:
    """Run (or reuse) SfM on the photo folder ``path`` and read the canonical result.

    query_every: every K-th registered image is a query (else ``test.txt``, else none);
        ``test_every`` is an alias (``query_every`` wins when both are given).
    matcher: "auto" | "exhaustive" | "sequential".
    sfm_max_side: resize the photos for SfM (the scene keeps that size).
    undistort: "crop" | "keep", for the colmap reader of the SfM scene.
    """
    from ...sfm.pairs import MATCHERS
    from ...sfm.pipeline import run_sfm  # sfm depends on data, so it is imported here, on use
    from . import colmap

    check_choice("matcher", matcher, MATCHERS)
    check_choice("undistort", undistort, UNDISTORT_MODES)
    path = Path(path)
    if not detect(path):
        raise SceneError(f"{path}: not a folder of images (it must hold only image files, and optionally test.txt)")
    if query_every is None and test_every:
        query_every = test_every
    names = list_images(path)
    queries = None if query_every else _read_queries(path)
    if queries is not None:
        unknown = [q for q in queries if q not in set(names)]
        if unknown:
            raise SceneError(f"{path / 'test.txt'}: {unknown[0]} is not an image of the folder")
    cache = cache_dir(path)
    scene_dir = cache / "scene"
    want = {"images": [file_stamp(path / n) for n in names], "matcher": matcher, "max_side": sfm_max_side,
            "query_every": query_every, "queries": sorted(queries) if queries is not None else None}
    if not _reuse(path, scene_dir, want, explicit=query_every is not None or queries is not None, progress=progress):
        cache.mkdir(parents=True, exist_ok=True)
        report = run_sfm(path, scene_dir, query_every=query_every, queries=queries, matcher=matcher,
                         max_side=sfm_max_side, progress=progress, work_dir=cache / "work", keep_work=True,
                         overwrite=True, name=path.resolve().name)
        _write_want(scene_dir, want)
        if report.unregistered:
            log.warning("%s: %d of %d images did not register: %s", path, len(report.unregistered),
                        report.num_images, ", ".join(report.unregistered[:20]))
    scene = colmap.read(scene_dir, undistort=undistort)
    scene.format = "images"
    scene.meta = {**scene.meta, "source": str(path.resolve()), "sfm_cache": str(cache)}
    return scene


def _reuse(path: Path, scene_dir: Path, want: dict, explicit: bool, progress: bool) -> bool:
    """True (and says so) when ``scene_dir`` holds SfM of the same images and options, and
    with the wanted query split when one is ``explicit`` (else with the split it has)."""
    split_keys = ("query_every", "queries")
    meta = _scene_meta(scene_dir)
    have = (meta or {}).get("sfm", {}).get("request") or {}
    same_sfm = meta is not None and (scene_dir / "sparse").is_dir() and all(
        have.get(k) == v for k, v in want.items() if k not in split_keys)
    if not same_sfm or (explicit and not all(have.get(k) == want[k] for k in split_keys)):
        return False
    split = (f"every {have['query_every']}-th image a query" if have.get("query_every")
             else f"{len(have['queries'])} listed queries" if have.get("queries") else "no queries")
    log.info("%s: reusing the SfM scene in %s (%s)", path, scene_dir, split)
    if progress:
        print(f"sfm: reusing {scene_dir} (same images and options; {split})", flush=True)
    return True


def _scene_meta(scene_dir: Path) -> Optional[dict]:
    try:
        meta = json.loads((scene_dir / "scene.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and isinstance(meta.get("sfm"), dict) else None


def _write_want(scene_dir: Path, want: dict) -> None:
    sj = scene_dir / "scene.json"
    meta = json.loads(sj.read_text())
    meta["sfm"]["request"] = want
    write_json(meta, sj)
