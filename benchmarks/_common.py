"""Shared by the benchmark scripts: the work folder and the scene a SCENE argument means."""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Optional


def work_and_scene(scene_arg: str, work: Optional[Path], prefix: str, seed: int = 0):
    """(work folder, loaded Scene): ``scene_arg`` is a scene folder, or 'generated' for
    the embedded room, generated into WORK/scene once and reused."""
    from gsplatloc.data import load_scene

    work = work or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    if scene_arg == "generated":
        from gsplatloc.synthetic import make_scene

        scene_dir = work / "scene"
        if not (scene_dir / "sparse").exists():
            make_scene(scene_dir, seed=seed, overwrite=True)
    else:
        scene_dir = Path(scene_arg)
    return work, load_scene(scene_dir)
