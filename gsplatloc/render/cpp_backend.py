"""The "cpp" backend of :func:`gsplatloc.render.rasterize`: compiled CPU rendering.

Two compiled passes, each forward and backward behind one
:class:`torch.autograd.Function`:

* projection and SH colour (:func:`project_cpp`, ``csrc/project_cpu.cpp``; OpenMP over
  Gaussians): the EWA projection of :func:`.projection.project_gaussians` and the
  per-Gaussian RGB of ``rasterize._gaussian_colors`` fused per Gaussian, with gradients
  to means, quats, scales and colors. It has no gradient for viewmat / K: when either
  requires grad, ``rasterize`` keeps the PyTorch autograd projection (as it does when
  :data:`FUSED_PROJECTION` is False);
* tile binning and the front-to-back compositing (:func:`composite_cpp`,
  ``csrc/rasterize_cpu.cpp``; OpenMP over 16x16 tiles).

The same extension carries the photometric warp's per-level sums (:func:`warp_terms`,
``gsplatloc/localize/csrc/warp_cpu.cpp``), used by :mod:`gsplatloc.localize.warp`, the
localizer's two matching searches (:func:`nearest_top2` and :func:`guided_best`,
``gsplatloc/localize/csrc/match_cpu.cpp``), used by :mod:`gsplatloc.localize.matching`
and :mod:`gsplatloc.localize.guided`, and the training loss's SSIM (:func:`ssim_cpp`,
``gsplatloc/mapping/csrc/ssim_cpu.cpp``), used by :func:`gsplatloc.mapping.losses.ssim`;
its Python bindings are ``csrc/module.cpp``. Each caller picks the compiled or its
reference path by :func:`use_compiled`.

Same semantics as the torch backend (:mod:`.projection`, :mod:`.sh`, :mod:`.composite`,
:mod:`.tiles`): the outputs agree to float rounding (radii and visibility exactly, but
for a 3-sigma radius within rounding of an integer).

The extension is compiled on first use with ``torch.utils.cpp_extension.load`` (ninja,
a C++ compiler with OpenMP; ~0.5-1.2 minutes, once per machine) into
``~/.cache/gsplatloc/torch_extensions/`` (``GSPLATLOC_CACHE_DIR`` overrides the
``~/.cache/gsplatloc`` part), in a directory keyed by the sources, the flags, the
torch version and the CPU (the code is built with ``-march=native``), so that a home
directory shared between different machines never loads a foreign build (and torch's
install folder: each virtual environment has its own); it compiles copies of the
sources kept in that directory, so that checkouts of the same code share one build.
torch's loader holds a file lock while it builds: concurrent first uses wait for one
build. Nothing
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
from typing import Optional

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["CACHE_ENV", "FUSED_PROJECTION", "cpp_status", "composite_cpp", "float32_cpu", "guided_best",
           "load_extension", "nearest_top2", "project_cpp", "ssim_cpp", "use_compiled", "warp_terms"]

#: environment variable: cache root (default ~/.cache/gsplatloc)
CACHE_ENV = "GSPLATLOC_CACHE_DIR"
#: the extension's sources, relative to the package folder: the Python bindings (the one
#: file with pybind11's headers, <torch/python.h>), the renderer's two passes, the
#: photometric warp's per-level sums (:func:`warp_terms`), Coarse's descriptor matching
#: and Fine's guided matching (:func:`nearest_top2`, :func:`guided_best`) and the training
#: loss's SSIM (:func:`ssim_cpp`)
_SOURCES = ("render/csrc/module.cpp", "render/csrc/rasterize_cpu.cpp", "render/csrc/project_cpu.cpp",
            "localize/csrc/warp_cpu.cpp", "localize/csrc/match_cpu.cpp", "mapping/csrc/ssim_cpu.cpp")
_CFLAGS = ("-O3", "-march=native", "-fopenmp")
if platform.machine().lower() in ("x86_64", "amd64"):
    # the compositing loops run over 16 float lanes (one 4x4 pixel block): one AVX-512
    # register where -march=native has it (GCC's default for such CPUs is 256-bit)
    _CFLAGS += ("-mprefer-vector-width=512",)
_LDFLAGS = ("-fopenmp",)

#: the cpp backend projects the Gaussians and evaluates their SH colours in the compiled
#: code (:func:`project_cpp`); False: in PyTorch autograd, as the torch backend does (a
#: switch for benchmarks and tests, read at every render)
FUSED_PROJECTION = True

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
    # torch's folder too: the compile commands name its headers and libraries, so two
    # virtual environments sharing one build folder would rebuild each other's extension
    for part in (*_CFLAGS, *_LDFLAGS, torch.__version__, os.path.dirname(torch.__file__),
                 platform.python_version(), _cpu_signature()):
        h.update(part.encode())
    name = f"gsplatloc_render_cpu_{h.hexdigest()[:16]}"
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "gsplatloc")
    return name, root / "torch_extensions" / name


def _ensure_ninja_on_path() -> None:
    """torch's loader runs ``ninja`` from PATH: put the PyPI package's first (a
    dependency, so normally there), else this interpreter's bin directory where no ninja
    is on PATH. Always the same ninja: a system ninja of another version, found only when
    the virtual environment is not activated, rebuilt the extension (two minutes) each
    time the two alternated on one build folder (measured: ninja 1.11.1 and 1.13.2)."""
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
    package = Path(__file__).resolve().parents[1]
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
        rgb, dsum, alpha, feat, *binning = _ext().forward(
            st.tensors(means2d, conics, opacities, base_vals, feat_vals), st.width,
            st.height, st.feat_rows)
        ctx.binning = binning  # packed Gaussians, tile offsets and lists: binned once per step
        return rgb, dsum, alpha, feat

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_dsum, g_alpha, g_feat):
        means2d, conics, opacities, base_vals, feat_vals = ctx.saved_tensors
        st = ctx.st
        h, w = st.height, st.width
        empty = base_vals.new_zeros(0)  # a zero gradient
        g_out = [empty if g is None else g.to(base_vals.dtype).contiguous().view(-1)
                 for g in (g_rgb, g_dsum, g_alpha)]
        if g_feat is None or feat_vals.shape[1] == 0:
            g_feat = feat_vals.new_zeros(0)
        else:
            g_feat = g_feat.to(feat_vals.dtype).contiguous()
        grads = _ext().backward(
            st.tensors(means2d, conics, opacities, base_vals, feat_vals), w, h,
            g_out, g_feat, ctx.binning)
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


class _ProjectCpp(torch.autograd.Function):
    """Projection + SH colour of all Gaussians (``csrc/project_cpu.cpp``); gradients to
    means, quats, scales and colors (not to viewmat / K: they must not require grad)."""

    @staticmethod
    def forward(ctx, means, quats, scales, colors, viewmat, K, cam_center, cfg):
        ctx.cfg = cfg
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(means, quats, scales, colors, viewmat, K, cam_center)
        m2, conics, depths, radii, visible, rgb = _ext().project_forward(
            means, quats, scales, colors, viewmat, K, cam_center, *cfg)
        ctx.mark_non_differentiable(radii, visible)
        return m2, conics, depths, radii, visible, rgb

    @staticmethod
    @once_differentiable
    def backward(ctx, g_m2, g_conics, g_depths, _g_radii, _g_visible, g_rgb):
        means, quats, scales, colors, viewmat, K, cam_center = ctx.saved_tensors
        empty = means.new_zeros(0)
        gs = [empty if g is None else g.to(means.dtype).contiguous()
              for g in (g_m2, g_conics, g_depths, g_rgb)]
        g_means, g_quats, g_scales, g_colors = _ext().project_backward(
            means, quats, scales, colors, viewmat, K, cam_center, *ctx.cfg, *gs)
        need = ctx.needs_input_grad
        return (g_means if need[0] else None, g_quats if need[1] else None,
                g_scales if need[2] else None, g_colors if need[3] else None, None, None,
                None, None)


def project_cpp(means: Tensor, quats: Tensor, scales: Tensor, colors: Tensor, viewmat: Tensor,
                K: Tensor, width: int, height: int, sh_degree: int | None = None,
                near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3):
    """:func:`.projection.project_gaussians` and the per-Gaussian colour of
    :func:`.rasterize._gaussian_colors` in one compiled pass (forward and backward).

    Args:
        means [N,3], quats [N,4], scales [N,3]: as ``project_gaussians``; colors [N,3]
            RGB, or [N,K,3] SH coefficients of degree ``sh_degree`` (rgb =
            max(SH + 0.5, 0) towards camera centre -> mean).
        viewmat [4,4], K [3,3]: constants here (no gradient; the caller keeps the torch
            projection when they require grad).

    Returns:
        (:class:`.projection.Projection`, rgb [N,3]), in the dtype of ``means``.
    """
    from .projection import Projection

    dtype = means.dtype
    tensors = [t.to(dtype).contiguous() for t in (means, quats, scales, colors)]
    viewmat, K = (t.detach().to(dtype).contiguous() for t in (viewmat, K))
    # the camera centre exactly as _gaussian_colors computes it (a mean placed at it
    # then has the zero direction in both)
    cam_center = (-(viewmat[:3, :3].transpose(0, 1) @ viewmat[:3, 3])).contiguous()
    cfg = (-1 if sh_degree is None else int(sh_degree), int(width), int(height),
           float(near_plane), float(far_plane), float(eps2d))
    m2, conics, depths, radii, visible, rgb = _ProjectCpp.apply(*tensors, viewmat, K,
                                                                cam_center, cfg)
    return Projection(means2d=m2, conics=conics, depths=depths, radii=radii,
                      visible=visible), rgb


def warp_terms(X: Tensor, ref: Tensor, query: Tensor, K: Tensor, R: Tensor, t: Tensor, ab: Tensor,
               huber: float, n_par: int, jacobian: bool) -> tuple[Tensor, Tensor, float, int]:
    """One pyramid level of the photometric warp at the relative pose (R, t), compiled:
    (H [n_par,n_par], g [n_par], Huber sum, valid pixels), the sums over the valid
    pixels and channels of w J J^T, w J r and the Huber loss (see
    ``gsplatloc.localize.warp._terms_torch``, the reference). Inputs float64 CPU: points
    X [P,3] in the reference camera, their colours ref [P,C], the query's colours and
    gradients query [H,W,3C] (channels last), K [3,3], R [3,3], t [3], (log gain, bias)
    ab [2]; H and g are zeros without ``jacobian``."""
    H, g, stats = _ext().warp_terms(X, ref, query, K, R, t, ab, float(huber), int(n_par), bool(jacobian))
    return H, g, float(stats[0]), int(stats[1])


def nearest_top2(desc: Tensor, targets: Tensor, second: bool) -> tuple[Tensor, Tensor, Optional[Tensor]]:
    """For descriptors [K,D] and targets [N,D] (float32 CPU): the most similar target [K]
    (int64), its dot product [K] and, with ``second``, the second largest dot product [K]
    (-2 with one target), compiled, without the [K,N] matrix (see
    ``gsplatloc.localize.matching.nearest_neighbours``, whose PyTorch path is the
    reference)."""
    arg, best, sec = _ext().nearest_top2(desc, targets, bool(second))
    return arg, best, sec if second else None


def guided_best(kp_uv, kp_desc: Tensor, pt_uv, pt_desc: Tensor, radius: float, max_candidates: int):
    """Fine's guided matching, compiled: for keypoints (pixels kp_uv [K,2], descriptors
    [K,D] float32) and projected points (pt_uv [M,2], [M,D]), among the at most
    ``max_candidates`` points nearest to each keypoint closer than ``radius`` px, the most
    similar: numpy (index [K] int64, -1 = none; similarity [K]; second-best similarity
    [K], -2 = none) (see ``gsplatloc.localize.guided.guided_matches``)."""
    kp = torch.as_tensor(kp_uv, dtype=torch.float64)
    pt = torch.as_tensor(pt_uv, dtype=torch.float64)
    j, s1, s2 = _ext().guided_best(kp, kp_desc, pt, pt_desc, float(radius), int(max_candidates))
    return j.numpy(), s1.numpy(), s2.numpy()


class _SsimCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y, window):
        value, blurred = _ext().ssim_forward(x, y, window)
        ctx.save_for_backward(x, y, window, blurred)
        return value

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, y, window, blurred = ctx.saved_tensors
        return _ext().ssim_backward(x, y, window, blurred, float(grad)), None, None


def ssim_cpp(x: Tensor, y: Tensor, window: Tensor) -> Tensor:
    """Mean SSIM of two images x, y [H,W,C] (CPU, float32 or float64, one dtype) with the
    1-D Gaussian ``window`` [K] (odd K), compiled (see ``gsplatloc.mapping.losses``, whose
    PyTorch path is the reference); differentiable in x only (y is the target)."""
    return _SsimCpp.apply(x.contiguous(), y.detach().contiguous(), window.to(x.dtype).contiguous())
