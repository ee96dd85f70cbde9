"""Settings and outcome of the photometric warp refinement (Base's step)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

from ..util.config import ConfigError, check_config


@dataclass
class WarpConfig:
    solver: Literal["gn", "adam"] = "gn"
    """Robust Gauss-Newton / Levenberg-Marquardt, or the paper's Adam."""
    levels: int = 4
    """Pyramid levels of the Gauss-Newton solver, the finest at full resolution."""
    iterations: tuple = (15, 12, 10, 8)
    """Gauss-Newton iterations per level, coarse to fine (the last repeats on extra levels)."""
    backend: Literal["auto", "torch", "cpp"] = "auto"
    """Who evaluates the Gauss-Newton normal equations: the compiled CPU kernel, PyTorch, or cpp where it loads."""
    adam_iterations: int = 250
    """Adam steps (the paper: 250 indoor, 350 outdoor)."""
    adam_lr: float = 1e-3
    """Adam learning rate (the paper's)."""
    record: bool = False
    """Keep the pose after every iteration (for figures)."""

    def __post_init__(self) -> None:
        check_config(self, integers=("levels", "adam_iterations"), positive=("levels", "adam_lr"),
                     nonnegative=("adam_iterations",))
        its = tuple(self.iterations)
        if not its or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in its):
            raise ConfigError(f"WarpConfig.iterations = {self.iterations!r}: expected non-negative integers per level")


@dataclass
class WarpResult:
    """The refined world-to-camera pose and how the solver got there."""

    R: torch.Tensor  # [3,3]
    t: torch.Tensor  # [3]
    loss: float  # final robust mean residual at the finest level (best pose)
    initial_loss: float
    iterations: int
    num_pixels: int
    history: list = field(default_factory=list)  # [(R, t)] per iteration when recorded


def compose(Rrel: torch.Tensor, trel: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor):
    """World-to-camera pose (float32 R [3,3], t [3]) of T_rel * T_0."""
    R0 = R0.to(Rrel)
    t0 = t0.to(Rrel)
    return (Rrel @ R0).float(), (Rrel @ t0 + trel).float()
