"""The compiled CPU kernels: one C++/OpenMP extension, built on first use.

Its sources are the renderer's projection and compositing (``render/csrc``), the
photometric warp's per-level sums and the two matching searches (``localize/csrc``) and
the training loss's SSIM (``mapping/csrc``); ``render/csrc/module.cpp`` holds the Python
bindings. Each stage wraps the kernels it uses (:mod:`gsplatloc.render.cpp_backend`,
:mod:`gsplatloc.localize.kernels`, :mod:`gsplatloc.mapping.kernels`) and picks the compiled
or its PyTorch reference path by :func:`use_compiled`.

The extension is compiled with ``torch.utils.cpp_extension.load`` (ninja, a C++ compiler
with OpenMP; about a minute, once per machine) into
``~/.cache/gsplatloc/torch_extensions/<name>`` (``GSPLATLOC_CACHE_DIR`` overrides
``~/.cache/gsplatloc``). The folder is keyed by the sources, the flags, the torch install,
the Python version and the CPU (the code is built with ``-march=native``), so a home
directory shared between machines or virtual environments never loads a foreign build;
it compiles copies of the sources kept there, so that checkouts of the same code share
one build. Nothing is built at import: :func:`cpp_status` builds or loads once per
process; where that fails it warns once and ``backend="auto"`` uses PyTorch.
"""
from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import threading
import warnings
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["CACHE_ENV", "cpp_status", "extension", "float32_cpu", "load_extension", "use_compiled"]

#: environment variable: cache root (default ~/.cache/gsplatloc)
CACHE_ENV = "GSPLATLOC_CACHE_DIR"
#: the extension's sources, relative to the package folder (module.cpp: the bindings)
_SOURCES = ("render/csrc/module.cpp", "render/csrc/rasterize_cpu.cpp", "render/csrc/project_cpu.cpp",
            "localize/csrc/warp_cpu.cpp", "localize/csrc/match_cpu.cpp", "mapping/csrc/ssim_cpu.cpp")
_CFLAGS = ("-O3", "-march=native", "-fopenmp")
if platform.machine().lower() in ("x86_64", "amd64"):
    # the compositing loops run over 16 float lanes (one 4x4 pixel block): one AVX-512
    # register where -march=native has it (GCC's default for such CPUs is 256-bit)
    _CFLAGS += ("-mprefer-vector-width=512",)
_LDFLAGS = ("-fopenmp",)

_lock = threading.Lock()
_state: dict = {}  # "ext": module | None, "why": str


def _cpu_signature() -> str:
    """Model name and ISA flags of this CPU (what -march=native compiles for)."""
    keys = ("model name", "flags", "cpu family", "model\t")
    lines: list[str] = []
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(keys) and line not in lines:
                    lines.append(line)
                if line.strip() == "":
                    break  # the first processor is enough
    except OSError:
        lines.append(platform.processor() or platform.machine())
    return "".join(lines)


def _build_dir(sources: list[Path]) -> tuple[str, Path]:
    h = hashlib.sha256()
    for src in sources:
        h.update(src.read_bytes())
    # torch's folder too: the compile commands name its headers and libraries
    for part in (*_CFLAGS, *_LDFLAGS, torch.__version__, os.path.dirname(torch.__file__),
                 platform.python_version(), _cpu_signature()):
        h.update(part.encode())
    name = f"gsplatloc_render_cpu_{h.hexdigest()[:16]}"
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "gsplatloc")
    return name, root / "torch_extensions" / name


def _ensure_ninja_on_path() -> None:
    """torch's loader runs ``ninja`` from PATH: put the PyPI package's first (a
    dependency, so normally there), else this interpreter's bin directory where no ninja
    is on PATH. Always the same ninja: two ninja versions alternating on one build folder
    rebuild the extension each time."""
    try:
        import ninja

        bin_dir = ninja.BIN_DIR
    except (ImportError, AttributeError):
        if shutil.which("ninja"):
            return
        bin_dir = os.path.dirname(sys.executable)
    path = os.environ.get("PATH", "")
    if path.split(os.pathsep)[0] != bin_dir:
        os.environ["PATH"] = bin_dir + os.pathsep + path


def _staged_sources(sources: list[Path], build_dir: Path) -> list[Path]:
    """Copies of ``sources`` inside ``build_dir``. The build folder is named by the
    sources' content, but ninja's rules name the sources' paths: compiled from their own
    paths, two checkouts (or installs) of the same code would rebuild each other's
    extension (minutes) every time they alternate."""
    staged = build_dir / "src"
    staged.mkdir(parents=True, exist_ok=True)
    out = []
    for src in sources:
        dst = staged / src.name
        data = src.read_bytes()
        if not dst.is_file() or dst.read_bytes() != data:
            tmp = dst.with_name(f"{dst.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, dst)
        out.append(dst)
    return out


def load_extension(verbose: bool = False):
    """Compile (first time) and import the extension; raises on any failure."""
    from torch.utils.cpp_extension import load

    _ensure_ninja_on_path()
    package = Path(__file__).resolve().parent
    sources = [package / s for s in _SOURCES]
    name, build_dir = _build_dir(sources)
    build_dir.mkdir(parents=True, exist_ok=True)
    sources = _staged_sources(sources, build_dir)
    return load(name=name, sources=[str(s) for s in sources],
                extra_cflags=list(_CFLAGS), extra_ldflags=list(_LDFLAGS),
                build_directory=str(build_dir), verbose=verbose)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    lines = [ln for ln in text.splitlines() if "error" in ln.lower()] or text.splitlines()
    return (lines[0] if lines else "").strip()[:300]


def cpp_status() -> tuple[bool, str]:
    """(usable, description) of the compiled CPU backend; builds/loads it once per
    process (the first call may take a minute). A failure warns once."""
    with _lock:
        if "why" not in _state:
            try:
                _state["ext"] = load_extension()
                _state["why"] = "compiled CPU backend loaded"
            except Exception as e:  # noqa: BLE001 - any build/load failure falls back
                _state["ext"] = None
                _state["why"] = (f"the compiled CPU backend could not be built or loaded "
                                 f"({type(e).__name__}: {_first_line(e)})")
                warnings.warn(f"gsplatloc: {_state['why']}; using the PyTorch backend",
                              RuntimeWarning, stacklevel=3)
        return _state["ext"] is not None, _state["why"]


def float32_cpu(*tensors: Tensor) -> bool:
    """Whether every tensor is float32 on the CPU (what the matching kernels take)."""
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


def use_compiled(backend: str, fits: bool, why_not: str, reference: str = "torch") -> bool:
    """Whether a kernel with a compiled and a reference path runs compiled. ``backend``:
    "auto" (compiled where the inputs fit, ``fits``, and the extension loads), "cpp"
    (required: ValueError(``why_not``) where the inputs do not fit, RuntimeError where the
    extension does not load) or ``reference`` (the reference path); else ValueError."""
    if backend not in ("auto", "cpp", reference):
        raise ValueError(f"backend {backend!r}: expected 'auto', 'cpp' or {reference!r}")
    if backend == reference:
        return False
    if backend == "cpp":
        if not fits:
            raise ValueError(why_not)
        ok, why = cpp_status()
        if not ok:
            raise RuntimeError(why)
        return True
    return fits and cpp_status()[0]


def extension():
    """The loaded extension module; RuntimeError (the cause) where it cannot load."""
    ok, why = cpp_status()
    if not ok:
        raise RuntimeError(why)
    return _state["ext"]
