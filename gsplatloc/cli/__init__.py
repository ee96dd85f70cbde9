"""The ``gsplatloc`` command line: a thin layer over the Python API (``docs/cli.md``)."""
from __future__ import annotations

from .parser import build_parser, main  # noqa: F401
