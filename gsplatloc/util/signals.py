"""Stopping a long-running command by SIGTERM as by Ctrl-C."""
from __future__ import annotations

import signal


def _raise_interrupt(*_) -> None:
    raise KeyboardInterrupt


def stop_on_signals() -> None:
    """SIGTERM (kill, a service manager) and SIGINT raise KeyboardInterrupt in the main thread,
    SIGINT also where the process started in the background with SIGINT ignored."""
    signal.signal(signal.SIGTERM, _raise_interrupt)
    signal.signal(signal.SIGINT, _raise_interrupt)
