"""The "cpp" backend of :func:`gsplatloc.render.rasterize`: compiled CPU compositing.

Projection and SH stay in PyTorch autograd (O(N), cheap); tile binning and the
front-to-back compositing, forward and backward, run in C++ with OpenMP over 16x16
tiles (``csrc/rasterize_cpu.cpp``), behind one :class:`torch.autograd.Function`.
Same semantics as the torch backend (:mod:`.composite`, :mod:`.tiles`): the outputs
agree to float rounding.

The extension is compiled on first use with ``torch.utils.cpp_extension.load`` (ninja,
a C++ compiler with OpenMP; ~30-60 s, once per machine) into
``~/.cache/gsplatloc/torch_extensions/`` (``GSPLATLOC_CACHE_DIR`` overrides the
``~/.cache/gsplatloc`` part), in a directory keyed by the sources, the flags, the
torch version and the CPU (the code is built with ``-march=native``), so that a home
directory shared between different machines never loads a foreign build. torch's loader
holds a file lock while it builds: concurrent first uses wait for one build. Nothing
is built at import: :func:`cpp_status` builds/loads once per process and caches the
answer; where that fails (no compiler, build error) it warns once (RuntimeWarning with
the cause) and ``backend="auto"`` uses the torch backend.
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
from torch.autograd.function import once_differentiable

__all__ = ["CACHE_ENV", "cpp_status", "composite_cpp", "load_extension"]

#: environment variable: cache root (default ~/.cache/gsplatloc)
CACHE_ENV = "GSPLATLOC_CACHE_DIR"
_SOURCES = ("rasterize_cpu.cpp",)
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
    for part in (*_CFLAGS, *_LDFLAGS, torch.__version__, platform.python_version(),
                 _cpu_signature()):
        h.update(part.encode())
    name = f"gsplatloc_render_cpu_{h.hexdigest()[:16]}"
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "gsplatloc")
    return name, root / "torch_extensions" / name


def _ensure_ninja_on_path() -> None:
    """torch's loader runs ``ninja`` from PATH: add the PyPI package's (or this
    interpreter's bin directory, a virtual environment not activated) when missing."""
    if shutil.which("ninja"):
        return
    try:
        import ninja

        bin_dir = ninja.BIN_DIR
    except (ImportError, AttributeError):
        bin_dir = os.path.dirname(sys.executable)
    os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")


def load_extension(verbose: bool = False):
    """Compile (first time) and import the extension; raises on any failure."""
    from torch.utils.cpp_extension import load

    _ensure_ninja_on_path()
    csrc = Path(__file__).with_name("csrc")
    sources = [csrc / s for s in _SOURCES]
    name, build_dir = _build_dir(sources)
    build_dir.mkdir(parents=True, exist_ok=True)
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


def _ext():
    ok, why = cpp_status()
    if not ok:
        raise RuntimeError(why)
    return _state["ext"]


class _Setup:
    """Non-tensor inputs of one composite: the listed Gaussians and the pixels."""

    def __init__(self, order: Tensor, radii: Tensor, pixel_slot: Tensor, width: int,
                 height: int, feat_rows: int):
        self.order, self.radii, self.pixel_slot = order, radii, pixel_slot
        self.width, self.height, self.feat_rows = width, height, feat_rows

    def tensors(self, means2d, conics, opacities, base_vals, feat_vals) -> list[Tensor]:
        return [means2d, conics, opacities, base_vals, feat_vals, self.order, self.radii,
                self.pixel_slot]


class _CompositeCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, base_vals, feat_vals, st):
        ctx.st = st
        ctx.save_for_backward(means2d, conics, opacities, base_vals, feat_vals)
        rgb, dsum, alpha, feat = _ext().forward(
            st.tensors(means2d, conics, opacities, base_vals, feat_vals), st.width,
            st.height, st.feat_rows)
        return rgb, dsum, alpha, feat

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_dsum, g_alpha, g_feat):
        means2d, conics, opacities, base_vals, feat_vals = ctx.saved_tensors
        st = ctx.st
        h, w = st.height, st.width
        g_base = base_vals.new_zeros(h, w, 5)
        for sl, g in ((slice(0, 3), g_rgb), (3, g_dsum), (4, g_alpha)):
            if g is not None:
                g_base[:, :, sl] = g
        if g_feat is None or feat_vals.shape[1] == 0:
            g_feat = feat_vals.new_zeros(0)
        else:
            g_feat = g_feat.to(feat_vals.dtype).contiguous()
        grads = _ext().backward(
            st.tensors(means2d, conics, opacities, base_vals, feat_vals), w, h,
            g_base.view(h * w, 5), g_feat)
        return (*grads, None)


def _pixel_slots(feature_pixels: Tensor, width: int,
                 height: int) -> tuple[Tensor, Tensor, int]:
    """[H*W] int32 row of every requested pixel in the composited subset (-1: not
    requested), [P] long: the subset row of each requested entry, and the row count."""
    pix = feature_pixels.to("cpu")
    if pix.numel() and (int(pix.min()) < 0 or int(pix.max()) >= width * height):
        raise ValueError("feature_pixels out of range [0, width * height)")
    uniq, inv = torch.unique(pix, return_inverse=True)
    slot = torch.full((width * height,), -1, dtype=torch.int32)
    slot[uniq] = torch.arange(uniq.numel(), dtype=torch.int32)
    return slot, inv, int(uniq.numel())


def composite_cpp(means2d: Tensor, conics: Tensor, opacities: Tensor, radii: Tensor,
                  depths: Tensor, active: Tensor, base_vals: Tensor, feat_vals: Tensor,
                  width: int, height: int, mode: str, feature_pixels: Tensor | None = None):
    """Composite with the compiled backend; the contract of :func:`.composite.composite`.

    Args:
        means2d [N,2], conics [N,3], opacities [N], radii [N] (int), depths [N]: of all
            Gaussians; ``active`` [N] bool selects the ones binned (visible, o >= 1/255).
        base_vals: [N,5] channels (r, g, b, depth, 1); feat_vals [N,D] (D may be 0).
        mode: "full" | "subset" (features at ``feature_pixels`` [P]) | "none".

    Returns:
        rgb [H,W,3], depth sum [H,W], alpha [H,W], features [H,W,D] | [P,D] | empty.
    """
    dtype = base_vals.dtype
    with torch.no_grad():  # the active Gaussians front to back (ties: by index)
        order = _ext().depth_order(depths.detach().contiguous(), active.contiguous())
        radii_o = radii[order].to(dtype).contiguous()
    if mode == "none":
        feat_vals = feat_vals.new_zeros(feat_vals.shape[0], 0)
    slot, inv = torch.zeros(0, dtype=torch.int32), None
    rows = width * height
    if mode == "subset":
        slot, inv, rows = _pixel_slots(feature_pixels, width, height)
    st = _Setup(order, radii_o, slot, width, height, rows)
    tensors = [t.contiguous() for t in (means2d, conics, opacities, base_vals, feat_vals)]
    rgb, dsum, alpha, feat = _CompositeCpp.apply(*tensors, st)
    if mode == "full":
        feat = feat.view(height, width, -1)
    elif mode == "subset":
        feat = feat[inv]
    return rgb, dsum, alpha, feat
