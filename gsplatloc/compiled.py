"""The compiled CPU kernels: one C++/OpenMP extension, built on first use.

Its sources are the renderer's projection and compositing (``render/csrc``), the
photometric warp's per-level sums and the two matching searches (``localize/csrc``) and
the training loss's SSIM (``mapping/csrc``); ``render/csrc/module.cpp`` holds the Python
bindings. Each stage wraps the kernels it uses (:mod:`gsplatloc.render.cpp_backend`,
:mod:`gsplatloc.localize.kernels`, :mod:`gsplatloc.mapping.kernels`) and picks the compiled
or its PyTorch reference path by :func:`use_compiled`.

CPU targets: on x86-64 the extension is built per target, each its own module and build
folder: ``scalar`` (``-march=x86-64``: the code's plain C++ paths), ``avx2``
(``-march=x86-64-v3``: the AVX2 paths) and ``avx512`` (``-march=x86-64-v4``: the AVX-512
paths). ``GSPLATLOC_CPU_TARGET`` picks the process's target (also ``native``:
``-march=native``); by default it is the best one this CPU runs (:func:`cpu_targets`, read
from ``/proc/cpuinfo``). Elsewhere (not x86-64, or no ``/proc/cpuinfo``) the one build is
``native``. :func:`target` serves another target's build within a block (the tests run
every CPU path this way); the modules of several targets load side by side.

The extension is compiled with ``torch.utils.cpp_extension.load`` (ninja, a C++ compiler
with OpenMP; about a minute per target, once per machine) into
``~/.cache/gsplatloc/torch_extensions/<name>`` (``GSPLATLOC_CACHE_DIR`` overrides
``~/.cache/gsplatloc``). The folder is keyed by the sources, the flags, the torch install,
the Python version (and, for ``native``, the CPU), so a home directory shared between
machines or virtual environments never loads a foreign build; it compiles copies of the
sources kept there, so that checkouts of the same code share one build. Nothing is built
at import: :func:`cpp_status` builds or loads a target once per process; where that fails
it warns once and ``backend="auto"`` uses PyTorch.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import os
import platform
import shutil
import sys
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["CACHE_ENV", "TARGETS", "TARGET_ENV", "build_all", "cpp_status", "cpu_targets", "current_target",
           "extension", "float32_cpu", "load_extension", "process_target", "target",
           "target_unavailable", "use_compiled"]

#: environment variable: cache root (default ~/.cache/gsplatloc)
CACHE_ENV = "GSPLATLOC_CACHE_DIR"
#: environment variable: the process's CPU target (default: the best this CPU runs)
TARGET_ENV = "GSPLATLOC_CPU_TARGET"
#: the named x86-64 targets, worst to best
TARGETS = ("scalar", "avx2", "avx512")
#: the extension's sources, relative to the package folder (module.cpp: the bindings)
_SOURCES = ("render/csrc/module.cpp", "render/csrc/rasterize_cpu.cpp", "render/csrc/project_cpu.cpp",
            "localize/csrc/warp_cpu.cpp", "localize/csrc/match_cpu.cpp", "mapping/csrc/ssim_cpu.cpp")
_CFLAGS = ("-O3", "-fopenmp")
_LDFLAGS = ("-fopenmp",)
# the compositing loops run over 16 float lanes (one 4x4 pixel block): one AVX-512
# register (GCC's default vector width for such CPUs is 256-bit)
_WIDE = "-mprefer-vector-width=512"
_TARGET_FLAGS = {"scalar": ("-march=x86-64",), "avx2": ("-march=x86-64-v3",),
                 "avx512": ("-march=x86-64-v4", _WIDE), "native": ("-march=native",)}
# the /proc/cpuinfo flags of each x86-64 level (x86-64-v2, -v3, -v4)
_V2 = ("cx16", "lahf_lm", "popcnt", "pni", "sse4_1", "sse4_2", "ssse3")
_V3 = (*_V2, "abm", "avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "movbe", "xsave")
_TARGET_NEEDS = {"scalar": (), "avx2": _V3,
                 "avx512": (*_V3, "avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl")}

_lock = threading.Lock()
_state: dict[str, tuple[object | None, str]] = {}  # target -> (module | None, why)
_selected: contextvars.ContextVar[str | None] = contextvars.ContextVar("gsplatloc_cpu_target",
                                                                       default=None)


def _is_x86() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64")


@functools.lru_cache(maxsize=1)
def _cpu_lines() -> tuple[str, ...]:
    """Model name, family and ISA flags lines of this CPU's first processor (empty where
    /proc/cpuinfo cannot be read)."""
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
        pass
    return tuple(lines)


def _cpu_flags() -> frozenset[str] | None:
    """This CPU's ISA flags (None where they cannot be read)."""
    for line in _cpu_lines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return None


def _cpu_signature() -> str:
    """What ``-march=native`` compiles for: this CPU's model and ISA flags."""
    return "".join(_cpu_lines()) or platform.processor() or platform.machine()


def target_unavailable(name: str) -> str | None:
    """Why this CPU cannot run target ``name`` (one line), None where it can;
    ValueError for a name not in :data:`TARGETS`."""
    if name not in TARGETS:
        raise ValueError(f"CPU target {name!r}: expected one of {TARGETS}")
    if not _is_x86():
        return f"CPU target {name!r} not applicable on {platform.machine()} (only the native build)"
    flags = _cpu_flags()
    if flags is None:
        return f"CPU target {name!r}: this CPU's flags cannot be read (no /proc/cpuinfo)"
    missing = [f for f in _TARGET_NEEDS[name] if f not in flags]
    return f"CPU target {name!r}: this CPU lacks {', '.join(missing)}" if missing else None


def cpu_targets() -> tuple[str, ...]:
    """The named targets this CPU runs, worst to best (empty where none applies)."""
    return tuple(t for t in TARGETS if target_unavailable(t) is None)


def process_target() -> str:
    """The target of the process's build: ``GSPLATLOC_CPU_TARGET``, else the best this CPU
    runs, else "native"; ValueError (one line) for a value this CPU cannot run."""
    value = os.environ.get(TARGET_ENV, "").strip().lower()
    if not value:
        return (cpu_targets() or ("native",))[-1]
    if value == "native":
        return value
    if value not in TARGETS:
        raise ValueError(f"{TARGET_ENV}={value!r}: expected one of {(*TARGETS, 'native')}")
    why = target_unavailable(value)
    if why is not None:
        raise ValueError(f"{TARGET_ENV}={value!r}: {why}")
    return value


def current_target() -> str:
    """The target :func:`extension` serves now: the one :func:`target` selects, else the
    process's."""
    return _selected.get() or process_target()


@contextlib.contextmanager
def target(name: str) -> Iterator[None]:
    """Within the block (this thread), :func:`extension` and :func:`cpp_status` serve
    target ``name``'s build; ValueError where this CPU cannot run it."""
    why = None if name == "native" else target_unavailable(name)
    if why is not None:
        raise ValueError(why)
    token = _selected.set(name)
    try:
        yield
    finally:
        _selected.reset(token)


def _flags(name: str) -> tuple[str, ...]:
    flags = _CFLAGS + _TARGET_FLAGS[name]
    if name == "native" and _is_x86() and "avx512f" in (_cpu_flags() or ()):
        flags += (_WIDE,)
    return flags


def _build_dir(sources: list[Path], name: str | None = None) -> tuple[str, Path]:
    """(module name, build folder) of target ``name`` (default: the current one)."""
    name = name or current_target()
    h = hashlib.sha256()
    for src in sources:
        h.update(src.read_bytes())
    # torch's folder too: the compile commands name its headers and libraries
    parts = [*_flags(name), *_LDFLAGS, torch.__version__, os.path.dirname(torch.__file__),
             platform.python_version()]
    if name == "native":
        parts.append(_cpu_signature())
    for part in parts:
        h.update(part.encode())
    module = f"gsplatloc_render_cpu_{name}_{h.hexdigest()[:16]}"
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "gsplatloc")
    return module, root / "torch_extensions" / module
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


def load_extension(verbose: bool = False, target: str | None = None):
    """Compile (first time) and import target ``target``'s extension (default: the
    current one); raises on any failure."""
    from torch.utils.cpp_extension import load

    _ensure_ninja_on_path()
    name = target or current_target()
    package = Path(__file__).resolve().parent
    sources = [package / s for s in _SOURCES]
    module, build_dir = _build_dir(sources, name)
    build_dir.mkdir(parents=True, exist_ok=True)
    sources = _staged_sources(sources, build_dir)
    return load(name=module, sources=[str(s) for s in sources],
                extra_cflags=list(_flags(name)), extra_ldflags=list(_LDFLAGS),
                build_directory=str(build_dir), verbose=verbose)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    lines = [ln for ln in text.splitlines() if "error" in ln.lower()] or text.splitlines()
    return (lines[0] if lines else "").strip()[:300]


def _load(name: str) -> tuple[object | None, str]:
    """(module, why) of target ``name``; (None, the cause) with one warning where the
    build or the import fails."""
    try:
        return load_extension(target=name), f"compiled CPU backend loaded (target {name})"
    except Exception as e:  # noqa: BLE001 - any build/load failure falls back
        why = (f"the compiled CPU backend (target {name}) could not be built or loaded "
               f"({type(e).__name__}: {_first_line(e)})")
        warnings.warn(f"gsplatloc: {why}; using the PyTorch backend", RuntimeWarning, stacklevel=5)
        return None, why


def _status() -> tuple[object | None, str]:
    """(module | None, why) of the current target, built or loaded once per process."""
    name = current_target()
    with _lock:
        if name not in _state:
            _state[name] = _load(name)
        return _state[name]


def cpp_status() -> tuple[bool, str]:
    """(usable, description) of the compiled CPU backend of the current target; builds
    or loads it once per process (the first call may take a minute). A failure warns
    once; ValueError where ``GSPLATLOC_CPU_TARGET`` names a target this CPU cannot run."""
    ext, why = _status()
    return ext is not None, why


def build_all() -> list[tuple[str, bool, str]]:
    """Builds (or loads) every target this CPU runs and the process's: (target, usable,
    description) of each (``make compiled`` runs it before the tests)."""
    out = []
    for name in dict.fromkeys((*cpu_targets(), process_target())):
        with target(name):
            ok, why = cpp_status()
        out.append((name, ok, why))
    return out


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
    """The loaded extension module of the current target; RuntimeError (the cause) where
    it cannot load."""
    ext, why = _status()
    if ext is None:
        raise RuntimeError(why)
    return ext
