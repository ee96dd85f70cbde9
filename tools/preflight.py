"""Checks the system parts `make install` needs, before the virtual environment is made.

Prints one line per missing part, naming what is slower or skipped without it, and
exits 0; exits 1 only where nothing can work (Python too old, or no ``venv`` /
``ensurepip`` while the environment does not exist yet), with the command to run.
Uses only the standard library: it runs on the system Python.

    python3 tools/preflight.py [--venv .venv]
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path
from typing import Optional

MIN_PYTHON = (3, 10)
NO_KERNELS = "the compiled CPU kernels cannot be built: the PyTorch backend serves (slower) and the compiled-kernel tests skip"
OPENMP_PROGRAM = r"""
#include <omp.h>
#include <cstdio>
int main() {
    int n = 0;
#pragma omp parallel reduction(+ : n)
    n += omp_get_thread_num() >= 0;
    std::printf("%d\n", n);
    return n > 0 ? 0 : 1;
}
"""


def apt_venv_package() -> str:
    """Debian / Ubuntu package that carries ``ensurepip`` for this interpreter."""
    return f"python3.{sys.version_info.minor}-venv"


def check_python() -> Optional[str]:
    """A fatal line when this Python is older than the package needs, else None."""
    if sys.version_info[:2] >= MIN_PYTHON:
        return None
    return (f"preflight: Python {sys.version.split()[0]} is too old (gsplatloc needs "
            f"{MIN_PYTHON[0]}.{MIN_PYTHON[1]} or newer): run make PYTHON=python3.12 (or another newer python)")


def check_venv(venv: Path) -> tuple[Optional[str], bool]:
    """(line, fatal) for the ``venv`` module with ``ensurepip`` (Debian: python3-venv)."""
    missing = [m for m in ("venv", "ensurepip") if importlib.util.find_spec(m) is None]
    if not missing:
        return None, False
    exists = (venv / "bin" / "python").exists()
    line = (f"preflight: missing Python's {' and '.join(missing)} module (python3-venv): "
            f"{'the existing ' + str(venv) + ' is used' if exists else 'no virtual environment can be made'}; "
            f"install it: sudo apt-get install {apt_venv_package()}")
    return line, not exists


def compiler() -> str:
    """The C++ compiler torch's extension loader runs: ``$CXX``, else ``c++``."""
    return os.environ.get("CXX", "c++")


def check_openmp(cxx: str) -> Optional[str]:
    """A line when ``cxx`` is missing or cannot build and run a tiny OpenMP program."""
    path = shutil.which(cxx)
    if path is None:
        return f"preflight: missing a C++ compiler ({cxx} not on PATH): {NO_KERNELS}; install one: sudo apt-get install g++"
    with tempfile.TemporaryDirectory(prefix="gsplatloc-preflight-") as tmp:
        src, exe = Path(tmp) / "omp.cpp", Path(tmp) / "omp"
        src.write_text(OPENMP_PROGRAM)
        try:
            built = subprocess.run([path, "-fopenmp", str(src), "-o", str(exe)], capture_output=True,
                                   text=True, timeout=120)
            ran = subprocess.run([str(exe)], capture_output=True, timeout=30) if built.returncode == 0 else None
        except (OSError, subprocess.TimeoutExpired) as e:
            return f"preflight: the C++ compiler {cxx} could not build an OpenMP program ({e}): {NO_KERNELS}"
    if built.returncode != 0:
        errors = [ln for ln in built.stderr.splitlines() if "error" in ln.lower() or "undefined" in ln]
        first = next((ln for ln in errors if not ln.startswith("collect2")), built.stderr.strip()[:200])
        return (f"preflight: the C++ compiler {cxx} cannot build an OpenMP program ({first.strip()}): "
                f"{NO_KERNELS}; install g++ (sudo apt-get install g++) or OpenMP for {cxx} (libomp-dev)")
    if ran is None or ran.returncode != 0:
        return f"preflight: an OpenMP program built by {cxx} does not run: {NO_KERNELS}"
    return None


def check_python_headers() -> Optional[str]:
    """A line when Python.h (the headers the extension compiles against) is missing."""
    include = Path(sysconfig.get_paths()["include"])
    if (include / "Python.h").is_file():
        return None
    return (f"preflight: missing the Python headers ({include}/Python.h): {NO_KERNELS}; "
            f"install them: sudo apt-get install python3.{sys.version_info.minor}-dev")


def main(argv: Optional[list] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--venv", type=Path, default=Path(".venv"), help="the virtual environment to be made")
    args = ap.parse_args(argv)
    fatal = check_python()
    if fatal:
        print(fatal)
        return 1
    venv_line, venv_fatal = check_venv(args.venv)
    lines = [ln for ln in (venv_line, check_openmp(compiler()), check_python_headers()) if ln]
    for line in lines:
        print(line)
    if not lines:
        print(f"preflight: ok (venv, {compiler()} with OpenMP, Python.h)")
    return 1 if venv_fatal else 0


if __name__ == "__main__":
    sys.exit(main())
