"""The SfM work folder (database, raw model, frames) and the small JSON files kept there."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from ..util import to_jsonable, write_json

__all__ = ["WORK_ENTRIES", "clean_work", "default_work_dir", "patch_scene_json", "read_json"]

# what SfM writes into a work folder (removed after a run in a folder it did not create)
WORK_ENTRIES = ("database.db", "model", "sparse", "triangulated", "images", "frames", "pairs.txt",
                "sfm_key.json", "sfm_info.json", "frames_key.json")


def default_work_dir(out: Path) -> Path:
    """``<out>/../.<out name>.sfm-work``: the work folder when none is given."""
    out = Path(out)
    return out.parent / f".{out.name}.sfm-work"


def clean_work(work: Path, created: bool) -> None:
    """Remove the work folder if this run made it, else only what SfM writes there."""
    if created:
        shutil.rmtree(work, ignore_errors=True)
        return
    for n in WORK_ENTRIES:
        p = work / n
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def read_json(path: Path):
    """The JSON value in ``path``, None when missing or malformed."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def patch_scene_json(out: Path, sfm_updates: dict) -> None:
    """Update ``out/scene.json["sfm"]`` with ``sfm_updates`` (the final times after writing)."""
    sj = out / "scene.json"
    meta = read_json(sj) or {}
    meta.setdefault("sfm", {}).update(to_jsonable(sfm_updates))
    write_json(meta, sj)
