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


def check_device_name(device: str) -> str:
    """A device option's spelling (auto, cpu, cuda, cuda:N), without asking for CUDA."""
    ok = device in DEVICES or (isinstance(device, str) and device.startswith("cuda:")
                               and device[5:].isdigit())
    if not ok:
        raise GsplatlocError(f"unknown device {device!r} (auto, cpu, cuda or cuda:N)")
    return device
