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


def usable_cpus(cgroup_root: str = "/sys/fs/cgroup") -> int:
    """CPUs this process may use: its affinity mask, capped by a cgroup CPU quota (v2
    ``cpu.max`` or v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``, rounded up), at least 1.
    A container with a quota of 2 CPUs on a 64-core host gives 2, not 64."""
    import math
    import os
    from pathlib import Path

    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    root = Path(cgroup_root)
    quota = period = None
    try:
        parts = (root / "cpu.max").read_text().split()
        if parts and parts[0] != "max":
            quota, period = float(parts[0]), float(parts[1])
    except (OSError, ValueError, IndexError):
        try:
            quota = float((root / "cpu" / "cpu.cfs_quota_us").read_text())
            period = float((root / "cpu" / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            quota = None
    if quota is not None and period and quota > 0:
        n = min(n, max(1, math.ceil(quota / period)))
    return max(1, n)
