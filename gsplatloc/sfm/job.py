"""One :func:`~gsplatloc.sfm.pipeline.run_sfm` call: its arguments, work folder and stage
times (:class:`SfmJob`), and the progress printer (:class:`Say`)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

__all__ = ["Say", "SfmJob"]


class Say:
    """Prints ``sfm: <message>`` when enabled (the CLI's progress lines)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def __call__(self, msg: str) -> None:
        if self.enabled:
            print(f"sfm: {msg}", flush=True)


@dataclass
class SfmJob:
    """One :func:`~gsplatloc.sfm.pipeline.run_sfm` call: its arguments, the work folder and
    what the stages share."""

    pycolmap: object
    src: Path
    out: Path
    work: Path
    say: Say
    query_every: Optional[int]
    queries: Optional[Sequence[str]]
    matcher: str
    max_side: Optional[int]
    progress: bool
    fps: float
    blur_threshold: float
    max_features: int
    camera_model: str
    camera_mode: str
    overlap: int
    loop_keyframes: int
    num_threads: int
    seed: int
    undistort: str
    overwrite: bool
    name: Optional[str]
    t_start: float = field(default_factory=time.time)
    stage: dict = field(default_factory=dict)  # stage name -> seconds

    @property
    def db_path(self) -> Path:
        """The COLMAP database in the work folder."""
        return self.work / "database.db"

    @property
    def model_path(self) -> Path:
        """The raw SfM model (binary) in the work folder."""
        return self.work / "model"
