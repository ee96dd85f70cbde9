"""Tests of the compiled CPU backend ("cpp") of gsplatloc.render.rasterize.

Parity with the PyTorch backend (outputs and gradients w.r.t. every input, float64 and
float32, D = 64 (the specialised kernel) and other D, full and subset features), with
the slow per-pixel reference of tests/test_render.py, edge cases (image sizes not
multiples of 16, empty tiles, empty / fully culled scenes, Gaussians behind the camera,
tiny and huge scales), float64 gradcheck through the compiled autograd Function, the
selection rules and the fallback when the extension cannot be built.

The first test builds the extension (cached under ~/.cache/gsplatloc; about 40 s on two
cores the first time on a machine).
"""
from __future__ import annotations

import importlib
import math
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from gsplatloc.render import rasterize
from gsplatloc.render.projection import project_gaussians
from test_render import _maxdiff, _reference, _tiny_scene, make_scene

rasterize_mod = importlib.import_module("gsplatloc.render.rasterize")  # not the function
cpp_backend = importlib.import_module("gsplatloc.render.cpp_backend")
compiled = importlib.import_module("gsplatloc.compiled")  # the extension's loader
ENV = rasterize_mod.BACKEND_ENV
GRAD_KEYS = ("means", "quats", "scales", "opacities", "colors", "features", "background",
             "viewmat")
#: without viewmat: the cpp backend then projects in compiled code (project_cpp)
FUSED_KEYS = tuple(k for k in GRAD_KEYS if k != "viewmat")
OUT_KEYS = ("rgb", "depth", "alpha", "features")


def test_extension_builds_and_auto_selects_it(monkeypatch):
    ok, why = compiled.cpp_status()
    assert ok, why
    monkeypatch.delenv(ENV, raising=False)
    assert rasterize_mod.resolve_backend("auto", "cpu") == "cpp"
    assert rasterize_mod.resolve_backend("cpp", "cpu") == "cpp"
    assert rasterize_mod.resolve_backend("torch", "cpu") == "torch"


def test_import_builds_nothing():
    code = ("import sys, gsplatloc.render as r, gsplatloc.compiled as c; "
            "assert not c._state; assert 'torch.utils.cpp_extension' not in sys.modules; "
            "assert not any(m.startswith('gsplatloc_render_cpu') for m in sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_checkouts_of_the_same_code_share_one_build(tmp_path, monkeypatch):
    """The build folder is named by the sources' content and the sources are compiled
    from copies inside it, so another checkout of the same code reuses the build (ninja
    sees the same paths, untouched files); other code, or another torch install (another
    virtual environment: other header paths in the commands), gets another folder."""
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
        (d / "k.cpp").write_text("int f() { return 1; }\n")
    name_a, dir_a = compiled._build_dir([a / "k.cpp"])
    name_b, dir_b = compiled._build_dir([b / "k.cpp"])
    assert name_a == name_b and dir_a == dir_b
    (staged,) = compiled._staged_sources([a / "k.cpp"], tmp_path / name_a)
    assert staged.parent == tmp_path / name_a / "src" and staged.read_text() == (a / "k.cpp").read_text()
    stamp = staged.stat().st_mtime_ns
    assert compiled._staged_sources([b / "k.cpp"], tmp_path / name_a) == [staged]
    assert staged.stat().st_mtime_ns == stamp  # not rewritten: no rebuild
    (b / "k.cpp").write_text("int f() { return 2; }\n")
    assert compiled._build_dir([b / "k.cpp"])[0] != name_a
    monkeypatch.setattr(compiled.torch, "__file__", str(tmp_path / "venv2" / "torch" / "__init__.py"))
    assert compiled._build_dir([a / "k.cpp"])[0] != name_a


def test_the_pypi_ninja_builds_whatever_ninja_is_on_path(tmp_path, monkeypatch):
    """Another ninja first on PATH (a system one: the environment not activated) is not
    the one torch's loader runs: two ninja versions alternating on one build folder
    rebuilt the extension every time."""
    ninja = pytest.importorskip("ninja")
    other = tmp_path / "bin"
    other.mkdir()
    fake = other / "ninja"
    fake.write_text("#!/bin/sh\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{other}{os.pathsep}{os.environ.get('PATH', '')}")
    assert shutil.which("ninja") == str(fake)
    compiled._ensure_ninja_on_path()
    assert Path(shutil.which("ninja")).parent == Path(ninja.BIN_DIR)
    before = os.environ["PATH"]
    compiled._ensure_ninja_on_path()
    assert os.environ["PATH"] == before  # not prepended twice


def test_each_cpu_target_is_its_own_module(cpu_target):
    """The targets this CPU runs load side by side in one process, each its own module
    compiled with that target's SIMD paths (an exported C++ name answers per module)."""
    ext = compiled.extension()
    assert compiled.current_target() == cpu_target
    assert ext.isa() == cpu_target and ext.__name__.startswith(f"gsplatloc_render_cpu_{cpu_target}_")
    for other in compiled.cpu_targets():
        with compiled.target(other):
            assert compiled.extension().isa() == other
    assert compiled.extension() is ext


def test_default_and_environment_cpu_target(monkeypatch):
    """Default: the best target this CPU runs; GSPLATLOC_CPU_TARGET picks another (read on
    every use, the builds cached per target)."""
    monkeypatch.delenv(compiled.TARGET_ENV, raising=False)
    runs = compiled.cpu_targets()
    assert compiled.process_target() == (runs[-1] if runs else "native")
    if not runs:
        pytest.skip("no named CPU target on this machine")
    monkeypatch.setenv(compiled.TARGET_ENV, runs[0])
    assert compiled.process_target() == runs[0]
    ok, why = compiled.cpp_status()
    assert ok, why
    assert compiled.extension().isa() == runs[0]


def test_cpu_targets_follow_the_cpu_flags(monkeypatch):
    """An AVX2 CPU without AVX-512: avx512 is refused by a one-line error (environment
    variable and target()); not x86-64: no named target, the native build."""
    from helpers import one_line_error

    monkeypatch.delenv(compiled.TARGET_ENV, raising=False)
    monkeypatch.setattr(compiled.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(compiled, "_cpu_flags", lambda: frozenset(compiled._TARGET_NEEDS["avx2"]))
    assert compiled.cpu_targets() == ("scalar", "avx2") and compiled.process_target() == "avx2"
    assert "lacks avx512f, avx512bw" in compiled.target_unavailable("avx512")
    monkeypatch.setenv(compiled.TARGET_ENV, "avx512")
    with pytest.raises(ValueError) as e:
        compiled.cpp_status()
    one_line_error(e, compiled.TARGET_ENV, "lacks avx512f")
    with pytest.raises(ValueError, match="lacks avx512f"):
        with compiled.target("avx512"):
            pass
    monkeypatch.setenv(compiled.TARGET_ENV, "avx3")
    with pytest.raises(ValueError) as e:
        compiled.process_target()
    one_line_error(e, "'avx3'", "expected one of")
    monkeypatch.delenv(compiled.TARGET_ENV)
    monkeypatch.setattr(compiled.platform, "machine", lambda: "aarch64")
    assert compiled.cpu_targets() == () and compiled.process_target() == "native"
    assert "not applicable on aarch64" in compiled.target_unavailable("scalar")


@pytest.fixture()
def built():
    ok, why = compiled.cpp_status()
    if not ok:
        pytest.skip(f"compiled backend unavailable: {why} (test_extension_builds fails)")


def _render(scene, backend, **kw):
    s = dict(scene)
    return rasterize(s.pop("means"), s.pop("quats"), s.pop("scales"), s.pop("opacities"),
                     s.pop("colors"), s.pop("viewmat"), s.pop("K"), s.pop("width"),
                     s.pop("height"), features=s.pop("features"),
                     background=s.pop("background"), backend=backend, **kw)


def _assert_same_outputs(a, b, tol):
    for key in OUT_KEYS:
        if getattr(a, key) is None:
            assert getattr(b, key) is None, key
            continue
        assert getattr(a, key).shape == getattr(b, key).shape, key
        assert getattr(a, key).dtype == getattr(b, key).dtype, key
        assert _maxdiff(getattr(a, key), getattr(b, key)) <= tol, key
    assert torch.equal(a.radii, b.radii) and torch.equal(a.visible, b.visible)
    for key in ("means2d", "depths"):  # the compiled projection: float rounding
        ta, tb = getattr(a, key), getattr(b, key)
        assert _maxdiff(ta, tb) <= tol * (1.0 + (float(ta.abs().max()) if ta.numel() else 0))


def _grads(scene, backend, keys=GRAD_KEYS, seed=0, **kw):
    ins = {k: scene[k].clone().requires_grad_(True) for k in keys}
    out = _render(dict(scene, **ins), backend, **kw)
    out.means2d.retain_grad()
    g = torch.Generator().manual_seed(seed)
    loss = 0.0
    for t in (out.rgb, out.features, out.depth, out.alpha):
        if t is not None:
            loss = loss + (t * torch.randn(t.shape, generator=g, dtype=t.dtype)).sum()
    loss.backward()
    grads = {k: ins[k].grad for k in keys}
    grads["means2d"] = out.means2d.grad
    return grads


def _assert_same_grads(ga, gb, rel):
    for k in ga:
        assert gb[k] is not None, k
        scale = float(ga[k].abs().max()) + 1e-12
        assert _maxdiff(ga[k], gb[k]) / scale <= rel, k


# --------------------------------------------------------------------------- forward


@pytest.mark.parametrize("W,H,n,seed,D", [(16, 16, 60, 0, 5), (37, 23, 150, 1, 64),
                                          (70, 45, 400, 3, 3), (100, 33, 900, 5, 64),
                                          (8, 40, 120, 6, 1)])
def test_matches_torch_and_reference(cpu_target, W, H, n, seed, D):
    scene = make_scene(n, W, H, seed=seed, D=D, behind=5)
    a = _render(scene, "torch")
    b = _render(scene, "cpp")
    _assert_same_outputs(a, b, 1e-10)
    ref = _reference(scene)
    for key in OUT_KEYS:
        assert _maxdiff(getattr(b, key), ref[key]) < 1e-4, key
    assert torch.equal(b.radii, ref["radii"])


@pytest.mark.parametrize("D", [64, 7])
def test_float32_matches_torch(cpu_target, D):
    scene = make_scene(600, 83, 61, seed=7, D=D, behind=3)
    s32 = {k: (v.float() if torch.is_tensor(v) else v) for k, v in scene.items()}
    a = _render(s32, "torch")
    b = _render(s32, "cpp")
    assert b.rgb.dtype == torch.float32 and b.features.dtype == torch.float32
    _assert_same_outputs(a, b, 2e-4)
    for keys in (GRAD_KEYS, FUSED_KEYS):  # torch / compiled projection in the cpp backend
        ga = _grads(s32, "torch", keys)
        gb = _grads(s32, "cpp", keys)
        _assert_same_grads(ga, gb, 1e-3)


def test_large_outputs_come_from_reused_blocks(built):
    """Outputs of 8 MB and more (here a 64-D float32 feature image of 8.5 MB, and the
    10 MB feature gradient of 40k Gaussians) come from a pool of reused blocks, so that no
    render faults a fresh mapping in: a freed output's block serves the next render,
    which must overwrite all of it. A sparse scene (mostly empty tiles) rendered into the
    block of a dense one, and gradients in a block that held others, match the torch
    backend."""
    W, H = 260, 128

    def f32(scene):
        return {k: (v.float() if torch.is_tensor(v) else v) for k, v in scene.items()}

    dense = f32(make_scene(3000, W, H, seed=11, D=64))
    a = _render(dense, "cpp")
    assert a.features.nbytes >= 8 << 20
    ptr = a.features.data_ptr()
    del a
    sparse = f32(make_scene(40, W, H, seed=12, D=64))
    b = _render(sparse, "cpp")
    assert b.features.data_ptr() == ptr  # the dense render's block, reused
    _assert_same_outputs(_render(sparse, "torch"), b, 2e-4)
    del b
    many = [f32(make_scene(40_000, 64, 48, seed=s, D=64)) for s in (13, 14)]
    first = _grads(many[0], "cpp", FUSED_KEYS)
    assert first["features"].nbytes >= 8 << 20
    del first
    _assert_same_grads(_grads(many[1], "torch", FUSED_KEYS), _grads(many[1], "cpp", FUSED_KEYS), 1e-3)


def test_backward_reuses_the_forward_binning(built, monkeypatch):
    """The forward hands its binning (packed Gaussians [M,9], tile offsets, tile lists)
    to the backward; binned again from scratch (none passed) the gradients are the same
    bits, and a binning that does not fit the inputs is refused."""
    ext = compiled.extension()
    calls = []

    class Spy:
        def __getattr__(self, name):
            return getattr(ext, name)

        def backward(self, *args):
            calls.append(args)
            return ext.backward(*args)

    monkeypatch.setitem(compiled._state, compiled.current_target(), (Spy(), "spy"))
    scene = make_scene(700, 75, 41, seed=21, D=64)
    _grads(scene, "cpp")
    assert len(calls) == 1
    tensors, w, h, g_out, g_feat, binning = calls[0]
    packed, offsets, ranks = binning
    assert packed.shape[1] == 9 and offsets.numel() == ((w + 15) // 16) * ((h + 15) // 16) + 1
    assert ranks.numel() == int(offsets[-1]) > 0
    reused = ext.backward(tensors, w, h, g_out, g_feat, binning)
    again = ext.backward(tensors, w, h, g_out, g_feat, [])
    assert all(torch.equal(a, b) for a, b in zip(reused, again))
    with pytest.raises(RuntimeError, match="saved binning"):
        ext.backward(tensors, w, h, g_out, g_feat, [packed, offsets, ranks[:-1].clone()])
    # the output gradients: rgb [H*W*3], dsum and alpha [H*W], each empty where zero
    assert [g.numel() for g in g_out] == [3 * w * h, w * h, w * h]
    with pytest.raises(RuntimeError, match="g_rgb has the wrong size"):
        ext.backward(tensors, w, h, [g_out[0][:-1].clone(), *g_out[1:]], g_feat, binning)
    no_alpha = ext.backward(tensors, w, h, [*g_out[:2], g_out[2][:0]], g_feat, binning)
    zero_alpha = ext.backward(tensors, w, h, [*g_out[:2], torch.zeros_like(g_out[2])], g_feat,
                              binning)
    assert all(torch.equal(a, b) for a, b in zip(no_alpha, zero_alpha))


def test_feature_pixels_subset(built):
    W, H = 53, 38
    scene = make_scene(300, W, H, seed=8, D=64)
    g = torch.Generator().manual_seed(0)
    pix = torch.randint(0, W * H, (200,), generator=g)
    pix = torch.cat([pix, pix[:20], torch.tensor([0, W * H - 1, W - 1])])  # duplicates, corners
    a = _render(scene, "torch", feature_pixels=pix)
    b = _render(scene, "cpp", feature_pixels=pix)
    assert b.features.shape == (pix.numel(), 64)
    _assert_same_outputs(a, b, 1e-10)
    full = _render(scene, "cpp")
    assert _maxdiff(b.features, full.features.reshape(-1, 64)[pix]) < 1e-12
    empty = _render(scene, "cpp", feature_pixels=torch.zeros(0, dtype=torch.long))
    assert empty.features.shape == (0, 64)
    with pytest.raises(ValueError, match="out of range"):
        _render(scene, "cpp", feature_pixels=torch.tensor([W * H]))


def test_no_features_and_zero_dim(built):
    scene = make_scene(100, 30, 20, seed=9)
    a = _render(dict(scene, features=None), "torch")
    b = _render(dict(scene, features=None), "cpp")
    _assert_same_outputs(a, b, 1e-10)
    z = _render(dict(scene, features=scene["features"][:, :0]), "cpp")
    assert z.features.shape == (20, 30, 0)


# --------------------------------------------------------------------------- edge cases


def _edge_scenes():
    base = make_scene(200, 45, 29, seed=10, D=4, behind=20)
    empty = {k: (v[:0] if torch.is_tensor(v) and k not in ("viewmat", "K", "background")
                 else v) for k, v in base.items()}
    behind = dict(base, means=base["means"] - 100.0 * base["viewmat"][2, :3])  # all z < 0
    corner = make_scene(80, 70, 50, seed=11, D=4)
    corner["means"] = corner["means"] * 0.1  # a small cluster: most tiles empty
    faint = dict(base, opacities=torch.full_like(base["opacities"], 0.003))  # < 1/255
    sizes = base["scales"].clone()
    sizes[::3] *= 1e-4  # far below a pixel
    sizes[1::7] *= 40.0  # covering the image
    degenerate = dict(base, scales=sizes)
    flat = base["scales"].clone()
    flat[:, 2] = 0.0  # zero-thickness discs (eps2d keeps them rendered)
    return {"empty": empty, "behind": behind, "corner": corner, "faint": faint,
            "degenerate": degenerate, "flat": dict(base, scales=flat)}


@pytest.mark.parametrize("name", ["empty", "behind", "corner", "faint", "degenerate", "flat"])
def test_edge_cases_match_torch(cpu_target, name):
    scene = _edge_scenes()[name]
    a = _render(scene, "torch")
    b = _render(scene, "cpp")
    _assert_same_outputs(a, b, 1e-10)
    if name in ("empty", "behind", "faint"):
        assert not b.alpha.any() and torch.equal(b.rgb, a.rgb)
    if name == "empty":
        return
    for keys in (GRAD_KEYS, FUSED_KEYS):
        _assert_same_grads(_grads(scene, "torch", keys), _grads(scene, "cpp", keys), 1e-9)
    pix = torch.arange(0, scene["width"] * scene["height"], 7)
    a = _render(scene, "torch", feature_pixels=pix)
    b = _render(scene, "cpp", feature_pixels=pix)
    _assert_same_outputs(a, b, 1e-10)


def test_a_gaussian_stays_out_of_tiles_that_do_not_list_it(built):
    """The forward gathers 2x2 tiles at once; a Gaussian whose 3-sigma rectangle lists it
    only in tile 0 while its {alpha >= 1/255} ellipse (3.33 sigma at opacity 0.99) reaches
    the first pixel column of tile 1 must not show there (the tile rule of the torch
    backend), with D = 64 (the specialised kernel) and float32."""
    f, z, sigma, mx, my = 100.0, 2.0, 2.87, 7.0, 8.0  # sigma: px before the 0.3 px^2 dilation
    K = torch.tensor([[f, 0.0, 16.0], [0.0, f, 16.0], [0.0, 0.0, 1.0]])
    scene = dict(means=torch.tensor([[(mx - 16.0) / f * z, (my - 16.0) / f * z, z]]),
                 quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
                 scales=torch.full((1, 3), sigma * z / f), opacities=torch.tensor([0.99]),
                 colors=torch.tensor([[0.2, 0.7, 0.4]]), viewmat=torch.eye(4), K=K,
                 width=32, height=32, features=torch.randn(1, 64, generator=torch.Generator().manual_seed(0)),
                 background=torch.zeros(3))
    a = _render(scene, "torch")
    b = _render(scene, "cpp")
    _assert_same_outputs(a, b, 1e-6)
    assert float(b.alpha[:16, :16].max()) > 0.9  # the Gaussian renders in its tile
    # its rectangle [mx - 9, mx + 9] ends at the tile boundary x = 16 ...
    assert int(b.radii[0]) == 9
    # ... but its alpha at the pixel centre (16.5, 8.5) is above 1/255
    ca, cb, cc = project_gaussians(scene["means"], scene["quats"], scene["scales"], scene["viewmat"],
                                   K, 32, 32).conics[0].tolist()
    dx, dy = 16.5 - mx, 8.5 - my
    assert 0.99 * math.exp(-0.5 * (ca * dx * dx + 2 * cb * dx * dy + cc * dy * dy)) > 1.2 / 255
    assert not b.alpha[:, 16:].any() and not b.features[:, 16:].any()


# --------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "viewmat_grad"])
@pytest.mark.parametrize("seed,D,mode,sh_degree", [(0, 64, "full", None), (1, 5, "subset", 3),
                                                   (2, 64, "subset", 1), (3, 4, "none", 0),
                                                   (4, 3, "full", 2)])
def test_gradients_match_torch(cpu_target, seed, D, mode, sh_degree, fused):
    W, H = 41, 35
    scene = make_scene(300, W, H, seed=30 + seed, D=D, behind=4, sh_degree=sh_degree)
    kw = {"sh_degree": sh_degree}
    if mode == "none":
        scene["features"] = None
    if mode == "subset":
        g = torch.Generator().manual_seed(seed)
        kw["feature_pixels"] = torch.randint(0, W * H, (W * H // 5,), generator=g)
    keys = tuple(k for k in (FUSED_KEYS if fused else GRAD_KEYS)
                 if not (k == "features" and mode == "none"))
    ga = _grads(scene, "torch", keys, seed=seed, **kw)
    gb = _grads(scene, "cpp", keys, seed=seed, **kw)
    _assert_same_grads(ga, gb, 1e-9)


@pytest.mark.parametrize("keys", [GRAD_KEYS, FUSED_KEYS], ids=["viewmat_grad", "fused"])
def test_gradients_match_reference_autograd(built, keys):
    scene = make_scene(250, 48, 40, seed=21, D=4, behind=3)
    g = torch.Generator().manual_seed(1)
    w = {k: torch.randn(s, generator=g, dtype=torch.float64)
         for k, s in (("rgb", (40, 48, 3)), ("features", (40, 48, 4)), ("depth", (40, 48)),
                      ("alpha", (40, 48)))}

    def grads(render_fn):
        ins = {k: scene[k].clone().requires_grad_(True) for k in keys}
        o = render_fn(dict(scene, **ins))
        o = o if isinstance(o, dict) else o.__dict__
        sum(((o[k] * w[k]).sum() for k in w)).backward()
        return {k: ins[k].grad for k in keys}

    _assert_same_grads(grads(_reference), grads(lambda s: _render(s, "cpp")), 1e-8)


@pytest.mark.parametrize("keys", [GRAD_KEYS, FUSED_KEYS], ids=["viewmat_grad", "fused"])
def test_gradcheck_through_rasterize(built, keys):
    scene = _tiny_scene(0)
    pix = torch.tensor([0, 5, 30, 100, 250, 479, 300, 5])
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in keys)

    def fn(*args):
        s = dict(scene, **dict(zip(keys, args)))
        o = _render(s, "cpp")
        o2 = _render(s, "cpp", feature_pixels=pix)
        return o.rgb, o.features, o.depth, o.alpha, o2.features

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5,
                                    fast_mode=True)


def test_gradcheck_compiled_function(built):
    """The autograd Function itself, on screen-space inputs (float64)."""
    g = torch.Generator().manual_seed(3)
    dt = torch.float64
    W, H, n, D = 21, 18, 6, 3
    means2d = (torch.rand(n, 2, generator=g, dtype=dt) * torch.tensor([W, H])).requires_grad_()
    conics = torch.stack([torch.full((n,), 0.02, dtype=dt), torch.full((n,), 0.004, dtype=dt),
                          torch.full((n,), 0.03, dtype=dt)], 1)
    conics = (conics * (1 + torch.rand(n, 3, generator=g, dtype=dt))).requires_grad_()
    opac = (0.2 + 0.5 * torch.rand(n, generator=g, dtype=dt)).requires_grad_()
    base = torch.rand(n, 5, generator=g, dtype=dt).requires_grad_()
    feat = torch.randn(n, D, generator=g, dtype=dt).requires_grad_()
    radii = torch.full((n,), 30, dtype=torch.int32)
    depths = torch.rand(n, generator=g, dtype=dt)
    active = torch.ones(n, dtype=torch.bool)

    for mode, pix in (("full", None), ("subset", torch.tensor([3, 40, 40, 377]))):
        def fn(m2, cn, op, bv, fv, mode=mode, pix=pix):
            return cpp_backend.composite_cpp(m2, cn, op, radii, depths, active, bv, fv, W, H,
                                             mode, pix)

        assert torch.autograd.gradcheck(fn, (means2d, conics, opac, base, feat), eps=1e-6,
                                        atol=1e-6, rtol=1e-5)


def test_thread_count_invariance(cpu_target):
    # outputs and gradients bit for bit the same for any thread count: the backward sums
    # per block and merges in block order (blocks dealt dynamically: 3 threads on this
    # machine's 2 cores deal them unevenly)
    scene = make_scene(1500, 160, 96, seed=12, D=64)
    before = torch.get_num_threads()
    try:
        runs = []
        for threads in (1, 2, 3, 4):
            torch.set_num_threads(threads)
            runs.append((_render(scene, "cpp"), _grads(scene, "cpp")))
    finally:
        torch.set_num_threads(before)
    (a, ga), rest = runs[0], runs[1:]
    for b, gb in rest:
        _assert_same_outputs(a, b, 0.0)
        for k in ga:
            assert torch.equal(ga[k], gb[k]), k


# --------------------------------------------------------------------------- projection


def _hard_projection_scene(n, W, H, dtype, seed, kc=16):
    """Gaussians for the projection alone: behind the camera, beyond the far plane (see
    the far_plane of the tests), far outside the frustum (the tangent clamp of the
    Jacobian active), tiny, huge and zero-thickness scales, unnormalised and zero quats,
    one mean at the camera centre (zero SH direction), K = 16 SH coefficients."""
    scene = make_scene(n, W, H, seed=seed, dtype=dtype, sh_degree=3, behind=n // 10)
    g = torch.Generator().manual_seed(100 + seed)
    R, t = scene["viewmat"][:3, :3], scene["viewmat"][:3, 3]
    cam = scene["means"] @ R.T + t
    out = slice(n // 10, n // 3)  # x/z, y/z up to ~ +-4x the half field of view
    cam[out, :2] *= 1 + 5 * torch.rand(cam[out].shape[0], 2, generator=g, dtype=dtype)
    cam[n // 3: n // 3 + 5, 2] = torch.tensor([20.0, 30.0, 40.0, 1e-3, 0.0], dtype=dtype)
    means = (cam - t) @ R
    means[-1] = -(R.T @ t)  # exactly the camera centre: zero direction, depth 0
    quats = scene["quats"] * torch.exp(2 * torch.randn(n, 1, generator=g, dtype=dtype))
    quats[7] = 0.0
    scales = scene["scales"].clone()
    scales[1::9] *= 1e-6
    scales[2::9] *= 50.0
    scales[3::9, 1] = 0.0
    colors = 0.5 * torch.randn(n, kc, 3, generator=g, dtype=dtype)
    return dict(scene, means=means, quats=quats, scales=scales, colors=colors)


def _torch_projection(means, quats, scales, colors, viewmat, K, W, H, sh_degree, **kw):
    proj = project_gaussians(means, quats, scales, viewmat, K, W, H, **kw)
    return proj, rasterize_mod._gaussian_colors(means, colors, viewmat, sh_degree,
                                                means.dtype)


def _assert_rows_close(a, b, rtol, name):
    """|a - b| <= rtol * (largest |a| of the row + rtol * largest |a|): rows (Gaussians)
    of very different gradient size (the zero-direction one) are each held to rtol."""
    a2, b2 = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
    scale = a2.abs().amax(1, keepdim=True) + rtol * float(a2.abs().max())
    bad = (a2 - b2).abs() > rtol * scale
    assert not bad.any(), (name, int(bad.any(1).sum()), float((a2 - b2).abs().max()))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("sh_degree", [None, 0, 1, 2, 3])
def test_fused_projection_matches_torch(cpu_target, dtype, sh_degree):
    W, H, n = 57, 43, 400
    sc = _hard_projection_scene(n, W, H, dtype, seed=sh_degree or 0)
    colors = sc["colors"][:, 0] if sh_degree is None else sc["colors"]
    kw = dict(near_plane=0.05, far_plane=25.0, eps2d=0.3)
    vm, K = sc["viewmat"], sc["K"]
    ref_in = [t.clone().requires_grad_() for t in (sc["means"], sc["quats"], sc["scales"],
                                                   colors)]
    cpp_in = [t.detach().clone().requires_grad_() for t in ref_in]
    pa, rgb_a = _torch_projection(*ref_in, vm, K, W, H, sh_degree, **kw)
    pb, rgb_b = cpp_backend.project_cpp(*cpp_in, vm, K, W, H, sh_degree=sh_degree, **kw)
    # the scene has every kind of Gaussian
    z = pa.depths.detach()
    assert (z < 0).any() and (z > 25.0).any() and pa.visible.sum() > 50
    assert ((pa.means2d[:, 0] < -W) | (pa.means2d[:, 0] > 2 * W))[pa.visible].any()
    assert ((~pa.visible) & (z > 0.05) & (z < 25.0)).any()  # off-image culls
    rtol = 1e-10 if dtype == torch.float64 else 2e-4
    assert torch.equal(pa.visible, pb.visible) and torch.equal(pa.radii, pb.radii)
    assert pb.radii.dtype == torch.int32 and pb.visible.dtype == torch.bool
    for name, a, b in (("means2d", pa.means2d, pb.means2d), ("conics", pa.conics, pb.conics),
                       ("depths", pa.depths, pb.depths), ("rgb", rgb_a, rgb_b)):
        assert b.dtype == dtype and b.shape == a.shape and torch.isfinite(b).all(), name
        _assert_rows_close(a.detach(), b.detach(), rtol, name)
    assert torch.equal(pb.means2d[(z <= 0.05) | (z >= 25.0)].detach(),
                       torch.zeros_like(pb.means2d[(z <= 0.05) | (z >= 25.0)]))
    # gradients for random incoming gradients on every output (culled Gaussians included)
    g = torch.Generator().manual_seed(5)
    outs_a = (pa.means2d, pa.conics, pa.depths, rgb_a)
    outs_b = (pb.means2d, pb.conics, pb.depths, rgb_b)
    ws = [torch.randn(o.shape, generator=g, dtype=dtype) for o in outs_a]
    sum((o * w).sum() for o, w in zip(outs_a, ws)).backward()
    sum((o * w).sum() for o, w in zip(outs_b, ws)).backward()
    for name, a, b in zip(("means", "quats", "scales", "colors"), ref_in, cpp_in):
        assert torch.isfinite(b.grad).all(), name
        _assert_rows_close(a.grad, b.grad, 1e-9 if dtype == torch.float64 else 2e-3, name)
    if sh_degree is not None:  # coefficients beyond (d + 1)^2: exactly zero
        assert not cpp_in[3].grad[:, (sh_degree + 1) ** 2:].any()
    # one output at a time (the others' gradients absent, as in a partial loss)
    for k in range(4):
        ins = [t.detach().clone().requires_grad_() for t in ref_in]
        ref = [t.detach().clone().requires_grad_() for t in ref_in]
        pb, rgb_b = cpp_backend.project_cpp(*ins, vm, K, W, H, sh_degree=sh_degree, **kw)
        pa, rgb_a = _torch_projection(*ref, vm, K, W, H, sh_degree, **kw)
        ob = (pb.means2d, pb.conics, pb.depths, rgb_b)[k]
        oa = (pa.means2d, pa.conics, pa.depths, rgb_a)[k]
        (oa * ws[k]).sum().backward()
        (ob * ws[k]).sum().backward()
        for name, a, b in zip(("means", "quats", "scales", "colors"), ref, ins):
            if a.grad is None:
                assert b.grad is None or not b.grad.any(), (k, name)
            else:
                _assert_rows_close(a.grad, b.grad, 1e-9 if dtype == torch.float64 else 2e-3,
                                   (k, name))


def test_fused_projection_zero_gradients_of_culled(built):
    """Gaussians outside the depth range: means2d is the zero placeholder, so its
    gradient reaches nothing; the compiled pass agrees."""
    sc = _hard_projection_scene(200, 40, 30, torch.float64, seed=4)
    ins = [sc[k].clone().requires_grad_() for k in ("means", "quats", "scales", "colors")]
    p, _ = cpp_backend.project_cpp(*ins, sc["viewmat"], sc["K"], 40, 30, sh_degree=2)
    culled = (p.depths <= 0.01).detach()
    assert culled.sum() >= 20
    (p.means2d * 3.0).sum().backward()
    assert not ins[0].grad[culled].any() and ins[0].grad[~culled].abs().sum() > 0
    assert ins[1].grad is None or not ins[1].grad.any()


@pytest.mark.parametrize("sh_degree", [None, 1, 3])
def test_gradcheck_fused_projection(built, sh_degree):
    """The compiled projection Function in float64 w.r.t. means, quats, scales, colors
    (in front, behind, beyond far, and clamped-tangent Gaussians; no ties at the clamps)."""
    dt = torch.float64
    g = torch.Generator().manual_seed(11)
    W, H = 30, 24
    K = torch.tensor([[28.0, 0, 14.0], [0, 30.0, 12.5], [0, 0, 1]], dtype=dt)
    from test_render import _rot

    vm = torch.eye(4, dtype=dt)
    vm[:3, :3] = _rot(0.2, -0.1, 0.3, dt)
    vm[:3, 3] = torch.tensor([0.1, -0.3, 0.4], dtype=dt)
    cam = torch.tensor([[0.1, 0.2, 2.0], [-0.5, 0.3, 3.0], [4.0, -0.2, 2.5], [0.3, -3.5, 1.5],
                        [0.2, 0.1, -1.0], [0.0, 0.3, 9.0], [-0.4, -0.4, 1.2]], dtype=dt)
    means = (cam - vm[:3, 3]) @ vm[:3, :3]
    n = means.shape[0]
    quats = torch.randn(n, 4, generator=g, dtype=dt) * 1.7
    scales = 0.05 + 0.2 * torch.rand(n, 3, generator=g, dtype=dt)
    colors = (torch.rand(n, 3, generator=g, dtype=dt) if sh_degree is None
              else 0.3 * torch.randn(n, 16, 3, generator=g, dtype=dt) + 0.2)
    inputs = tuple(t.requires_grad_() for t in (means, quats, scales, colors))

    def fn(m, q, s, c):
        p, rgb = cpp_backend.project_cpp(m, q, s, c, vm, K, W, H, sh_degree=sh_degree,
                                         far_plane=8.0)
        return p.means2d, p.conics, p.depths, rgb

    p, _ = cpp_backend.project_cpp(*inputs, vm, K, W, H, sh_degree=sh_degree, far_plane=8.0)
    assert not p.visible.all() and p.visible.any()
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_cpp_backend_projection_paths(built):
    """cpp projects in compiled code unless viewmat / K require grad (then torch
    autograd, and viewmat gets its gradient)."""
    scene = make_scene(200, 40, 32, seed=41, D=3, behind=2, sh_degree=2)

    def render(backend, viewmat_grad):
        vm = scene["viewmat"].clone().requires_grad_(viewmat_grad)
        means = scene["means"].clone().requires_grad_()
        out = _render(dict(scene, viewmat=vm, means=means), backend, sh_degree=2)
        out.rgb.square().sum().backward()
        return out, vm.grad, means.grad

    def fused(out):
        return type(out.means2d.grad_fn).__name__.startswith("_ProjectCpp")

    o_t, gv_t, gm_t = render("torch", True)
    o_c, gv_c, gm_c = render("cpp", True)
    assert not fused(o_c) and gv_c is not None and gv_c.abs().sum() > 0
    assert _maxdiff(gv_t, gv_c) <= 1e-9 * float(gv_t.abs().max())
    o_f, gv_f, gm_f = render("cpp", False)
    assert fused(o_f) and gv_f is None
    assert _maxdiff(gm_t, gm_f) <= 1e-9 * float(gm_t.abs().max())
    assert _maxdiff(o_t.rgb.detach(), o_f.rgb.detach()) <= 1e-10
    kgrad = scene["K"].clone().requires_grad_()
    o_k = _render(dict(scene, K=kgrad), "cpp", sh_degree=2)
    assert not fused(o_k)
    o_k.rgb.sum().backward()
    assert kgrad.grad is not None


# --------------------------------------------------------------------------- selection


@pytest.fixture()
def fresh_status(monkeypatch):
    """A process state in which the extension has not been loaded yet."""
    monkeypatch.setattr(compiled, "_state", {})
    monkeypatch.delenv(ENV, raising=False)
    return monkeypatch


def test_fallback_when_the_build_fails(fresh_status):
    def broken(verbose=False, target=None):
        raise RuntimeError("Error building extension: c++: command not found")

    fresh_status.setattr(compiled, "load_extension", broken)
    scene = make_scene(150, 37, 23, seed=1, D=5)
    with pytest.warns(RuntimeWarning, match="command not found") as rec:
        out = _render(scene, "auto")
    assert len([w for w in rec if issubclass(w.category, RuntimeWarning)]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        assert rasterize_mod.resolve_backend("auto", "cpu") == "torch"
        again = _render(scene, "auto")
    ref = _reference(scene)
    for key in OUT_KEYS:
        assert _maxdiff(getattr(out, key), ref[key]) < 1e-4, key
        assert torch.equal(getattr(out, key), getattr(again, key))
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="command not found"):
        _render(scene, "cpp")


def test_environment_variable(fresh_status, built):
    fresh_status.setenv(ENV, "cpp")
    assert rasterize_mod.resolve_backend("auto", "cpu") == "cpp"
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="CPU tensors"):
        rasterize_mod.resolve_backend("auto", "cuda")
    fresh_status.setenv(ENV, "torch")  # disables the compiled backend: never even built
    fresh_status.setattr(compiled, "_state", {})
    fresh_status.setattr(rasterize_mod, "cpp_status", lambda: pytest.fail("probed"))
    assert rasterize_mod.resolve_backend("auto", "cpu") == "torch"
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="disabled"):
        rasterize_mod.resolve_backend("cpp", "cpu")
