"""Which torch device a ``--device auto|cpu|cuda[:N]`` option means on this machine."""
from __future__ import annotations

from ..errors import GsplatlocError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str) -> str:
    """"auto" -> "cuda" when available, else "cpu"; "cpu" and "cuda[:N]" are checked.

    Raises :class:`GsplatlocError` for an unknown name or CUDA on a machine without it.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise GsplatlocError("--device cuda requested but CUDA is not available (use --device cpu)")
    if device != "cpu" and not device.startswith("cuda"):
        raise GsplatlocError(f"unknown device {device!r} (auto, cpu or cuda)")
    return device
