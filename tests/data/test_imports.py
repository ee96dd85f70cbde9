"""Layering: structure from motion builds on the scene data, never the other way round."""
from __future__ import annotations

import subprocess
import sys


def test_importing_data_does_not_import_sfm():
    """``gsplatloc.data`` (every reader, the photos one included) loads without
    ``gsplatloc.sfm``: the photos reader imports it when it runs SfM."""
    code = ("import sys, gsplatloc.data, gsplatloc.data.readers.photos\n"
            "from gsplatloc.data.readers.registry import FORMATS, _module\n"
            "[_module(f) for f in FORMATS]\n"
            "print(sorted(m for m in sys.modules if m.startswith('gsplatloc.sfm')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"gsplatloc.data imported {done.stdout.strip()}"
