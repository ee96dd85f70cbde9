"""Training checkpoints: ``OUT/checkpoint.pt`` holds everything a resumed run needs to
continue exactly as an uninterrupted one (parameters, Adam moments, densification
statistics, random generator, view order, exposure model)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional

import torch
from tqdm.auto import tqdm

from ..util import atomic_path
from .config import TrainConfig

if TYPE_CHECKING:
    from .trainer import Trainer

CHECKPOINT = "checkpoint.pt"


def config_key(cfg: TrainConfig) -> dict:
    """The settings a checkpoint must agree on to be resumed (everything but bookkeeping)."""
    d = cfg.to_dict()
    for k in ("evaluate", "device"):
        d.pop(k, None)
    return d


def save_checkpoint(trainer: "Trainer", path: Path) -> None:
    """Write ``trainer``'s checkpoint to ``path`` (a temporary file, then renamed)."""
    with atomic_path(path) as tmp:
        torch.save(trainer.state_dict(), tmp)


def load_checkpoint(ckpt: Optional[Path], cfg: TrainConfig, progress: bool) -> Optional[dict]:
    """The checkpoint's state if there is one made with the same settings, else None."""
    if ckpt is None or not ckpt.is_file():
        return None
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if state.get("config") != config_key(cfg):
        if progress:
            tqdm.write(f"{ckpt}: checkpoint was made with other settings; starting afresh")
        return None
    return state
