"""``gsplatloc make-scene`` as a user runs it: a real subprocess of the installed command."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

GSPLATLOC = Path(sys.executable).with_name("gsplatloc")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(GSPLATLOC), "make-scene", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(not GSPLATLOC.is_file(), reason="the gsplatloc command is not installed beside this Python")
def test_make_scene_command_new_and_existing_folder(made_scene):
    done, out = made_scene  # `gsplatloc make-scene OUT --seed 3` into a new folder (the session's run)
    assert done.returncode == 0, done.stderr
    assert (out / "scene.json").is_file() and (out / "sparse" / "0").is_dir()
    assert "wrote" in done.stdout and str(out) in done.stdout

    again = _run(str(out))  # an existing, non-empty folder: one line, exit 2, nothing touched
    assert again.returncode == 2
    lines = again.stderr.strip().splitlines()
    assert len(lines) == 1 and "already exists" in lines[0] and "--overwrite" in lines[0], again.stderr
    assert (out / "scene.json").is_file()
