"""The render backend dispatch and the gsplat (CUDA) backend.

Runs everywhere: backend selection ("auto" on CPU tensors is torch; "gsplat" on CPU
raises a clear error; ``GSPLATLOC_RENDER_BACKEND``), gsplat never imported by
``import gsplatloc``, the cached probe, and the gsplat glue code
(:mod:`gsplatloc.render.gsplat_backend`) driven through a small pure-torch stand-in for
gsplat 1.5's five building blocks, which checks shapes, the means2d gradient, feature
pixels, SH, background and the radii convention without a GPU.

Skipped without CUDA and a working gsplat (marked ``cuda``): the real kernels against
the PyTorch backend on random scenes, and the whole pipeline (build_map + localize on
the generated room) with each backend.

Tolerances (gsplat vs the torch backend, both float32 on the same GPU):

* opacities <= 0.35 ("exact regime"): both backends composite exactly the same
  Gaussian-pixel pairs (the alpha >= 1/255 ellipse lies inside the 3-sigma box, and no
  alpha reaches the 0.99 clamp), so only float32 rounding (and gsplat's fast-math exp)
  separates them: at most 0.1% of the values off by more than 1e-4 of the value scale
  (a pair whose alpha is within rounding of the 1/255 cut can flip: up to 1/255 at one
  pixel, so the maximum is held to 1e-2), mean difference < 1e-5, gradients within
  1e-3 relative L2 error. (The stand-in measures ~1e-6 for all of these.)
* opacities up to 0.98: gsplat also renders the faint fringe (alpha < 0.011) between 3
  and 3.33 sigma where it spills into tiles outside the 3-sigma box (see
  gsplat_backend): mean absolute difference < 1e-4, max < 0.03 of the value scale,
  gradients within 2e-2 relative error. (The stand-in measures max 2e-3, mean 1e-6.)
"""
from __future__ import annotations

import importlib
import math
import subprocess
import sys
import types

import pytest
import torch

from gsplatloc.errors import GsplatlocError
from gsplatloc.render import rasterize

rasterize_mod = importlib.import_module("gsplatloc.render.rasterize")  # not the function
gsplat_backend = importlib.import_module("gsplatloc.render.gsplat_backend")
ENV = rasterize_mod.BACKEND_ENV


# --------------------------------------------------------------------------- scenes


def make_scene(n, W, H, seed=0, max_opacity=0.98, sh_degree=None, D=8, behind=5, device="cpu"):
    """Random float32 Gaussians in front of a tilted camera: 0.3 to 8 px on screen, some
    off-image, ``behind`` of them behind the camera."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    f = 0.9 * max(W, H)
    K = torch.tensor([[f, 0, 0.52 * W], [0, 1.05 * f, 0.47 * H], [0, 0, 1]])
    a, b = 0.2 + 0.05 * seed, -0.1
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    Ry = torch.tensor([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    R = Rx @ Ry
    t = torch.tensor([0.3, -0.2, 0.5])
    viewmat = torch.eye(4)
    viewmat[:3, :3], viewmat[:3, 3] = R, t
    z = u(n, lo=1.5, hi=6.0)
    z[:behind] = -z[:behind]
    px, py = u(n, lo=-0.15 * W, hi=1.15 * W), u(n, lo=-0.15 * H, hi=1.15 * H)
    cam = torch.stack([(px - K[0, 2]) / K[0, 0] * z.abs(), (py - K[1, 2]) / K[1, 1] * z.abs(), z], -1)
    scene = dict(
        means=(cam - t) @ R,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.exp(u(n, 3, lo=math.log(0.3), hi=math.log(8.0))) * z.abs()[:, None] / f,
        opacities=u(n, lo=0.02, hi=max_opacity),
        colors=u(n, 3) if sh_degree is None else 0.5 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g),
        viewmat=viewmat, K=K,
        features=torch.randn(n, D, generator=g) if D is not None else None,
        background=torch.tensor([0.1, 0.5, 0.9]),
    )
    scene = {k: (v.to(device) if v is not None else None) for k, v in scene.items()}
    scene.update(width=W, height=H, sh_degree=sh_degree)
    return scene


GRAD_KEYS = ("means", "quats", "scales", "opacities", "colors", "features", "viewmat", "background")


def render_with_grads(scene, backend, feature_pixels=None, render=None):
    """Render with every parameter requiring grad, backpropagate a fixed random linear
    loss on rgb, features, accumulated depth and alpha; return (out, grads)."""
    p = {k: (scene[k].detach().clone().requires_grad_(True) if k in GRAD_KEYS and scene[k] is not None
             else scene[k]) for k in scene}
    args = (p["means"], p["quats"], p["scales"], p["opacities"], p["colors"], p["viewmat"], p["K"],
            p["width"], p["height"])
    if render is None:
        out = rasterize(*args, features=p["features"], background=p["background"], sh_degree=p["sh_degree"],
                        feature_pixels=feature_pixels, backend=backend)
    else:
        out = render(*args, p["features"], p["background"], p["sh_degree"], feature_pixels, 0.01, 1e10, 0.3)
    if out.means2d.requires_grad:
        out.means2d.retain_grad()
    linear_loss(out.rgb, out.alpha, out.depth, out.features).backward()
    grads = {k: p[k].grad for k in GRAD_KEYS if torch.is_tensor(p[k])}
    return out, grads


def linear_loss(rgb, alpha, depth, features):
    """A fixed random linear function of the outputs (the accumulated depth, not the
    normalised one, so that faint pixels do not dominate)."""
    g = torch.Generator().manual_seed(7)

    def w(x):
        return torch.rand(x.shape, generator=g).to(x.device)

    loss = (rgb * w(rgb)).sum() + (alpha * w(alpha)).sum() + 0.1 * (depth * alpha * w(depth)).sum()
    if features is not None:
        loss = loss + (features * w(features)).sum()
    return loss


def _scale(x):
    return max(1.0, float(x.detach().abs().max()))


def _rel(a, b):
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-12))


def compare(a, b, *, exact: bool):
    """Assert gsplat output ``b`` agrees with torch output ``a`` (see the module docstring)."""
    pairs = [(getattr(a, k), getattr(b, k), k) for k in ("rgb", "alpha", "features")]
    # accumulated depth sum(w z) = depth * alpha: stable where alpha is tiny
    pairs.append(((a.depth * a.alpha).detach(), (b.depth * b.alpha).detach(), "depth*alpha"))
    for x, y, key in pairs:
        if x is None:
            assert y is None, key
            continue
        assert x.shape == y.shape, key
        if x.numel() == 0:
            continue
        d = (x.detach().float() - y.detach().float()).abs()
        s = _scale(x)
        stats = (key, float(d.max()) / s, float(d.mean()) / s, float((d > 1e-4 * s).double().mean()))
        if exact:
            # float32 rounding, plus the odd Gaussian-pixel pair whose alpha lies within
            # rounding of the 1/255 cut (gsplat's fast-math exp): such a flip moves one
            # pixel by up to 1/255 of the value scale
            assert stats[1] <= 1e-2 and stats[2] <= 1e-5 and stats[3] <= 1e-3, stats
        else:
            assert stats[1] <= 3e-2 and stats[2] <= 1e-4, stats
    both = a.visible & b.visible
    assert int(both.sum()) > 0
    assert (a.radii[both] - b.radii[both]).abs().max() <= 1
    assert not b.radii[~b.visible].any() and (b.radii[b.visible] > 0).all()
    assert torch.allclose(a.depths.detach().float(), b.depths.detach().float(), rtol=1e-5, atol=1e-5)


def compare_grads(ga, gb, a, b, *, exact: bool):
    tol = 1e-3 if exact else 2e-2
    for k, x in ga.items():
        y = gb[k]
        if x is None or x.numel() == 0:
            continue
        assert y is not None and torch.isfinite(y).all(), k
        if k == "background" or x.abs().max() == 0:
            continue
        assert _rel(y, x) <= tol, (k, _rel(y, x))
    both = a.visible & b.visible
    assert _rel(b.means2d.grad[both], a.means2d.grad[both]) <= tol
    assert not b.means2d.grad[~b.visible].any()


# --------------------------------------------------------------------------- selection (everywhere)


@pytest.fixture()
def clean_env(monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setattr(rasterize_mod, "_warned_fallback", False)
    return monkeypatch


def _args(s):
    return (s["means"], s["quats"], s["scales"], s["opacities"], s["colors"], s["viewmat"], s["K"],
            s["width"], s["height"])


def test_auto_on_cpu_is_a_cpu_backend(clean_env):
    """"auto" on CPU tensors: the compiled backend where it builds, else torch; never gsplat."""
    s = make_scene(40, 24, 20, seed=1)
    clean_env.setattr(rasterize_mod, "gsplat_status", lambda: pytest.fail("probed"))
    expected = "cpp" if rasterize_mod.cpp_status()[0] else "torch"
    assert rasterize_mod.resolve_backend("auto", "cpu") == expected
    a = rasterize(*_args(s), features=s["features"], background=s["background"], backend="auto")
    b = rasterize(*_args(s), features=s["features"], background=s["background"],
                  backend=expected)
    for key in ("rgb", "depth", "alpha", "features", "radii", "means2d"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key


def test_gsplat_on_cpu_is_a_clear_error(clean_env):
    s = make_scene(10, 16, 16, seed=2)
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="CUDA.*gsplat") as info:
        rasterize(*_args(s), backend="gsplat")
    assert isinstance(info.value, GsplatlocError) and isinstance(info.value, NotImplementedError)
    assert "backend='torch'" in str(info.value)
    with pytest.raises(ValueError, match="unknown backend"):
        rasterize(*_args(s), backend="cuda")


def test_environment_variable(clean_env):
    s = make_scene(10, 16, 16, seed=3)
    clean_env.setenv(ENV, "torch")
    # never probes gsplat, even for CUDA devices; an explicit gsplat request is refused
    clean_env.setattr(rasterize_mod, "gsplat_status", lambda: pytest.fail("probed"))
    assert rasterize_mod.resolve_backend("auto", "cuda") == "torch"
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="disabled"):
        rasterize_mod.resolve_backend("gsplat", "cuda")
    clean_env.setenv(ENV, "gsplat")  # "auto" now means an explicit gsplat: an error on CPU
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="CUDA"):
        rasterize(*_args(s))
    assert rasterize_mod.resolve_backend("torch", "cpu") == "torch"  # explicit torch still wins
    clean_env.setenv(ENV, "vulkan")
    with pytest.raises(ValueError, match=ENV):
        rasterize(*_args(s))


def test_auto_on_cuda_falls_back_to_torch_with_one_warning(clean_env):
    clean_env.setattr(rasterize_mod, "gsplat_status", lambda: (False, "gsplat is not installed"))
    with pytest.warns(RuntimeWarning, match="gsplat is not installed"):
        assert rasterize_mod.resolve_backend("auto", "cuda") == "torch"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert rasterize_mod.resolve_backend("auto", "cuda:0") == "torch"
    with pytest.raises(rasterize_mod.BackendUnavailableError, match="not installed"):
        rasterize_mod.resolve_backend("gsplat", "cuda")
    clean_env.setattr(rasterize_mod, "gsplat_status", lambda: (True, "gsplat 1.5.3"))
    assert rasterize_mod.resolve_backend("auto", "cuda") == "gsplat"
    assert rasterize_mod.resolve_backend("gsplat", "cuda") == "gsplat"


def test_probe_is_cached_and_explains_itself(monkeypatch):
    monkeypatch.setattr(gsplat_backend, "_STATUS", None)
    calls = []
    monkeypatch.setattr(gsplat_backend, "_probe", lambda: calls.append(1) or (False, "why"))
    assert gsplat_backend.gsplat_status() == (False, "why")
    assert gsplat_backend.gsplat_status() == (False, "why")
    assert len(calls) == 1


def test_probe_reasons(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gsplat_backend._probe() == (False, "CUDA is not available")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", None)  # import gsplat -> ImportError
    ok, why = gsplat_backend._probe()
    assert not ok and "not installed" in why and "gsplatloc[cuda]" in why
    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(__version__="1.4.0"))
    ok, why = gsplat_backend._probe()
    assert not ok and "too old" in why
    fake, cuda, backend = _fake_modules()
    backend._C = None
    monkeypatch.setitem(sys.modules, "gsplat", fake)
    monkeypatch.setitem(sys.modules, "gsplat.cuda", cuda)
    monkeypatch.setitem(sys.modules, "gsplat.cuda._backend", backend)
    ok, why = gsplat_backend._probe()
    assert not ok and "no CUDA extension" in why
    backend._C = object()
    assert gsplat_backend._probe() == (True, "gsplat 1.5.3")


def test_importing_gsplatloc_never_imports_gsplat():
    code = ("import sys, torch, gsplatloc, gsplatloc.render, gsplatloc.render.gsplat_backend\n"
            "from gsplatloc.render import rasterize\n"
            "out = rasterize(torch.zeros(1, 3) + torch.tensor([0., 0., 2.]), torch.tensor([[1., 0, 0, 0]]),\n"
            "                torch.full((1, 3), 0.1), torch.tensor([0.5]), torch.rand(1, 3), torch.eye(4),\n"
            "                torch.tensor([[20., 0, 8], [0, 20., 8], [0, 0, 1]]), 16, 16)\n"
            "assert out.alpha.max() > 0\n"
            "assert 'gsplat' not in sys.modules, 'gsplat was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- glue (everywhere)


def _fake_modules():
    """A pure-torch stand-in for gsplat 1.5's five building blocks (its documented
    semantics: uninitialised outputs for culled Gaussians, radii [1,N,2] of the
    opacity-aware box, alpha clamp 0.999, tiles of 16), slow but exact enough to check
    the glue. Returns (gsplat, gsplat.cuda, gsplat.cuda._backend) module objects."""
    from gsplatloc.render.projection import quat_scale_to_covar
    from gsplatloc.render.sh import eval_sh

    thr = 1.0 / 255.0

    def fully_fused_projection(means, covars, quats, scales, viewmats, Ks, width, height, eps2d=0.3,
                               near_plane=0.01, far_plane=1e10, radius_clip=0.0, packed=False,
                               sparse_grad=False, calc_compensations=False, camera_model="pinhole",
                               opacities=None):
        assert covars is None and not packed and viewmats.shape == (1, 4, 4) and Ks.shape == (1, 3, 3)
        for x in (means, quats, scales, viewmats, Ks, opacities):
            assert x.dtype == torch.float32
        R, t, K = viewmats[0, :3, :3], viewmats[0, :3, 3], Ks[0]
        x, y, z = (means @ R.T + t).unbind(-1)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        zs = torch.where(z.abs() > 1e-6, z, torch.ones_like(z))
        # tangents clamped to 1.3x the half field of view on each side
        tx = zs * torch.minimum((width - cx + 0.15 * width) / fx, torch.maximum(-(cx + 0.15 * width) / fx, x / zs))
        ty = zs * torch.minimum((height - cy + 0.15 * height) / fy, torch.maximum(-(cy + 0.15 * height) / fy, y / zs))
        zero = torch.zeros_like(z)
        J = torch.stack([fx / zs, zero, -fx * tx / zs ** 2, zero, fy / zs, -fy * ty / zs ** 2], -1).reshape(-1, 2, 3)
        c2 = J @ (R @ quat_scale_to_covar(quats, scales) @ R.T) @ J.transpose(-1, -2)
        a, b, c = c2[:, 0, 0] + eps2d, c2[:, 0, 1], c2[:, 1, 1] + eps2d
        det = a * c - b * b
        ok = (z >= near_plane) & (z <= far_plane) & (det > 0) & (opacities >= thr)
        ds = torch.where(ok, det, torch.ones_like(det))
        conics = torch.stack([c / ds, -b / ds, a / ds], -1)
        m2 = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
        with torch.no_grad():
            ext = torch.sqrt(2 * torch.log((opacities / thr).clamp_min(1))).clamp_max(3.33)
            rx, ry = torch.ceil(ext * a.clamp_min(0).sqrt()), torch.ceil(ext * c.clamp_min(0).sqrt())
            ok = ok & ((rx > radius_clip) | (ry > radius_clip))
            ok = ok & (m2[:, 0] + rx > 0) & (m2[:, 0] - rx < width) & (m2[:, 1] + ry > 0) & (m2[:, 1] - ry < height)
            radii = torch.where(ok[:, None], torch.stack([rx, ry], -1), 0 * rx[:, None]).int()
        nan = float("nan")  # gsplat leaves these uninitialised
        m2 = torch.where(ok[:, None], m2, torch.full_like(m2, nan))
        conics = torch.where(ok[:, None], conics, torch.full_like(conics, nan))
        depths = torch.where(ok, z, torch.full_like(z, nan)).detach()
        return radii[None], m2[None], depths[None], conics[None], None

    def spherical_harmonics(degrees_to_use, dirs, coeffs, masks=None):
        out = eval_sh(degrees_to_use, coeffs, dirs)
        return out if masks is None else torch.where(masks[:, None], out, torch.zeros_like(out))

    @torch.no_grad()
    def isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height, sort=True, segmented=False,
                    packed=False, n_images=None, image_ids=None, gaussian_ids=None):
        assert tile_size == 16 and not packed and not means2d.requires_grad
        m, r = means2d[0], radii[0].float()
        vis = (radii[0] > 0).all(-1)
        lo = torch.floor((m - r) / tile_size).clamp_min(0)
        hi = torch.minimum(torch.ceil((m + r) / tile_size), torch.tensor([tile_width, tile_height]).to(m))
        order = torch.argsort(torch.where(vis, depths[0], torch.full_like(depths[0], math.inf)))
        return None, (torch.cat([lo, hi], -1), vis), order[vis[order]]

    def isect_offset_encode(isect_ids, n_images, tile_width, tile_height):
        return isect_ids

    def rasterize_to_pixels(means2d, conics, colors, opacities, image_width, image_height, tile_size,
                            isect_offsets, flatten_ids, backgrounds=None, masks=None, packed=False,
                            absgrad=False):
        assert 0 < colors.shape[-1] <= 513 and colors.dtype == torch.float32
        rects, _ = isect_offsets
        W, H = image_width, image_height
        m, cn, col, op = means2d[0], conics[0], colors[0], opacities[0]
        v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        u, v = u.reshape(-1).to(m), v.reshape(-1).to(m)
        tx, ty = torch.div(u, tile_size, rounding_mode="floor"), torch.div(v, tile_size, rounding_mode="floor")
        T = torch.ones_like(u)
        done = torch.zeros_like(u, dtype=torch.bool)
        out = torch.zeros(u.shape[0], col.shape[1], dtype=m.dtype)
        for gi in flatten_ids.tolist():
            x0, y0, x1, y1 = rects[gi]
            dx, dy = m[gi, 0] - (u + 0.5), m[gi, 1] - (v + 0.5)
            sig = 0.5 * (cn[gi, 0] * dx * dx + cn[gi, 2] * dy * dy) + cn[gi, 1] * dx * dy
            alpha = torch.clamp_max(op[gi] * torch.exp(-sig), 0.999)
            use = (tx >= x0) & (tx < x1) & (ty >= y0) & (ty < y1) & ~done & (sig >= 0) & (alpha >= thr)
            nxt = T * (1 - alpha)
            stop = use & (nxt <= 1e-4)
            done, use = done | stop, use & ~stop
            out = out + torch.where(use, alpha * T, torch.zeros_like(T))[:, None] * col[gi]
            T = torch.where(use, nxt, T)
        return out.reshape(1, H, W, -1), (1 - T).reshape(1, H, W, 1)

    fake = types.ModuleType("gsplat")
    fake.__version__ = "1.5.3"
    for fn in (fully_fused_projection, spherical_harmonics, isect_tiles, isect_offset_encode, rasterize_to_pixels):
        setattr(fake, fn.__name__, fn)
    cuda = types.ModuleType("gsplat.cuda")
    backend = types.ModuleType("gsplat.cuda._backend")
    backend._C = object()
    fake.cuda, cuda._backend = cuda, backend
    return fake, cuda, backend


@pytest.fixture()
def fake_gsplat(monkeypatch):
    fake, cuda, backend = _fake_modules()
    monkeypatch.setitem(sys.modules, "gsplat", fake)
    monkeypatch.setitem(sys.modules, "gsplat.cuda", cuda)
    monkeypatch.setitem(sys.modules, "gsplat.cuda._backend", backend)
    return fake


@pytest.mark.parametrize("sh_degree,D,pixels", [(None, 8, False), (2, 5, True), (3, 0, False), (None, None, False)])
def test_glue_matches_torch_backend(fake_gsplat, sh_degree, D, pixels):
    s = make_scene(120, 40, 32, seed=4, max_opacity=0.35, sh_degree=sh_degree, D=D)
    pix = torch.randperm(40 * 32, generator=torch.Generator().manual_seed(0))[:150] if pixels else None
    a, ga = render_with_grads(s, "torch", pix)
    b, gb = render_with_grads(s, None, pix, render=gsplat_backend.rasterize_gsplat)
    assert b.rgb.shape == (32, 40, 3) and b.depth.shape == b.alpha.shape == (32, 40)
    assert b.radii.shape == (120,) and b.radii.dtype == torch.int32 and b.visible.dtype == torch.bool
    assert b.means2d.shape == (120, 2) and torch.isfinite(b.means2d).all() and not b.means2d[~b.visible].any()
    if D is None:
        assert b.features is None
    else:
        assert b.features.shape == ((150, D) if pixels else (32, 40, D))
    assert not b.visible[:5].any()  # behind the camera
    compare(a, b, exact=True)
    compare_grads(ga, gb, a, b, exact=True)


def test_glue_fringe_differences_are_bounded(fake_gsplat):
    s = make_scene(200, 48, 40, seed=5, max_opacity=0.98, D=4)
    a, ga = render_with_grads(s, "torch")
    b, gb = render_with_grads(s, None, render=gsplat_backend.rasterize_gsplat)
    compare(a, b, exact=False)
    compare_grads(ga, gb, a, b, exact=False)


def test_glue_float64_inputs_and_cpu_camera(fake_gsplat):
    s = make_scene(30, 24, 24, seed=6, max_opacity=0.35)
    s64 = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in s.items()}
    out = gsplat_backend.rasterize_gsplat(*_args(s64), s64["features"], None, None, None, 0.01, 1e10, 0.3)
    ref = rasterize(*_args(s), features=s["features"], backend="torch")
    assert out.rgb.dtype == torch.float32
    assert torch.allclose(out.rgb, ref.rgb, atol=1e-5)


# --------------------------------------------------------------------------- CUDA (real gsplat)


def _gsplat_usable() -> bool:
    return torch.cuda.is_available() and rasterize_mod._env_backend() != "torch" and gsplat_backend.gsplat_status()[0]


@pytest.fixture()
def gsplat_ready():
    if not _gsplat_usable():
        pytest.skip(f"gsplat unusable here: {gsplat_backend.gsplat_status()[1]}")


def _cuda_scene(**kw):
    return make_scene(device="cuda", **kw)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("seed,sh_degree,D", [(0, None, 64), (1, 3, 64), (2, 1, 5), (3, None, None)])
def test_gsplat_matches_torch_backend_cuda(gsplat_ready, seed, sh_degree, D):
    s = _cuda_scene(n=3000, W=160, H=120, seed=seed, max_opacity=0.35, sh_degree=sh_degree, D=D)
    assert rasterize_mod.resolve_backend("auto", "cuda") == "gsplat"
    a, ga = render_with_grads(s, "torch")
    b, gb = render_with_grads(s, "gsplat")
    assert b.rgb.is_cuda and b.rgb.dtype == torch.float32
    compare(a, b, exact=True)
    compare_grads(ga, gb, a, b, exact=True)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("seed", [4, 5])
def test_gsplat_fringe_differences_are_bounded_cuda(gsplat_ready, seed):
    s = _cuda_scene(n=4000, W=200, H=150, seed=seed, max_opacity=0.98, sh_degree=3, D=64)
    a, ga = render_with_grads(s, "torch")
    b, gb = render_with_grads(s, "gsplat")
    compare(a, b, exact=False)
    compare_grads(ga, gb, a, b, exact=False)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_composition_matches_gsplat_rasterization_cuda(gsplat_ready):
    """Our composition of gsplat's building blocks equals gsplat's own rasterization()
    ("RGB+ED" with SH, then the features as N-D colours), gradients and the screen-space
    gradient that densification reads included."""
    import gsplat

    s = _cuda_scene(n=3000, W=160, H=120, seed=8, max_opacity=0.98, sh_degree=3, D=64)
    ours, g_ours = render_with_grads(s, "gsplat")
    p = {k: (s[k].detach().clone().requires_grad_(True) if k in GRAD_KEYS and s[k] is not None else s[k])
         for k in s}
    W, H = s["width"], s["height"]
    common = dict(width=W, height=H, packed=False, eps2d=0.3, near_plane=0.01, far_plane=1e10)
    rgbd, alpha, meta = gsplat.rasterization(p["means"], p["quats"], p["scales"], p["opacities"], p["colors"],
                                             p["viewmat"][None], p["K"][None], sh_degree=3,
                                             backgrounds=p["background"][None], render_mode="RGB+ED", **common)
    feats, _, meta_f = gsplat.rasterization(p["means"], p["quats"], p["scales"], p["opacities"], p["features"],
                                            p["viewmat"][None], p["K"][None], **common)
    meta["means2d"].retain_grad()
    meta_f["means2d"].retain_grad()
    rgb, depth, alpha, feats = rgbd[0, ..., :3], rgbd[0, ..., 3], alpha[0, ..., 0], feats[0]
    linear_loss(rgb, alpha, depth, feats).backward()
    for key, ref in (("rgb", rgb), ("alpha", alpha), ("features", feats)):
        d = (getattr(ours, key).detach() - ref.detach()).abs().max()
        assert float(d) <= 1e-5 * _scale(ref), (key, float(d))
    d = (ours.depth * ours.alpha - depth * alpha).detach().abs().max()
    assert float(d) <= 1e-5 * _scale(depth * alpha), float(d)
    assert torch.equal(ours.visible, (meta["radii"][0] > 0).all(-1))
    # not viewmat: rasterization() takes the SH view direction from torch.inverse(viewmat),
    # whose gradient differs from that of -R^T t (used here and by the torch backend) in
    # the directions that leave the rigid transforms
    for k in ("means", "quats", "scales", "opacities", "colors", "features", "background"):
        assert _rel(g_ours[k], p[k].grad) <= 1e-4, (k, _rel(g_ours[k], p[k].grad))
    screen = meta["means2d"].grad[0] + meta_f["means2d"].grad[0]
    vis = ours.visible
    assert _rel(ours.means2d.grad[vis], screen[vis]) <= 1e-4


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gsplat_feature_pixels_cuda(gsplat_ready):
    s = _cuda_scene(n=2000, W=128, H=96, seed=6, max_opacity=0.35, sh_degree=2, D=64)
    pix = torch.randperm(128 * 96, device="cuda")[: 128 * 96 // 16]
    a, ga = render_with_grads(s, "torch", pix)
    b, gb = render_with_grads(s, "gsplat", pix)
    assert b.features.shape == (pix.numel(), 64)
    compare(a, b, exact=True)
    compare_grads(ga, gb, a, b, exact=True)
    full = rasterize(*_args(s), features=s["features"], sh_degree=2, backend="gsplat")
    assert torch.equal(full.features.reshape(-1, 64)[pix], b.features.detach())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gsplat_empty_and_culled_scenes_cuda(gsplat_ready):
    s = _cuda_scene(n=50, W=32, H=24, seed=7, max_opacity=0.9, behind=0)
    bg = s["background"]
    flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0], device="cuda"))
    away = flip @ s["viewmat"]  # turned by 180 degrees about the camera's y axis: all behind
    out = rasterize(*_args(dict(s, viewmat=away)), features=s["features"], background=bg, backend="gsplat")
    assert not out.visible.any() and out.alpha.abs().max() == 0
    assert torch.allclose(out.rgb, bg.expand(24, 32, 3)) and out.features.abs().max() == 0
    empty = {k: (v[:0] if k in ("means", "quats", "scales", "opacities", "colors", "features") else v)
             for k, v in s.items()}
    out = rasterize(*_args(empty), features=empty["features"], background=bg, backend="gsplat")
    assert torch.allclose(out.rgb, bg.expand(24, 32, 3)) and out.radii.shape == (0,)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("backend", ["torch", "gsplat"])
def test_pipeline_on_cuda(backend, room_scene, monkeypatch, tmp_path):
    """build_map + localize (coarse, base, fine) on the generated room with each backend."""
    if backend == "gsplat" and not _gsplat_usable():
        pytest.skip(f"gsplat unusable here: {gsplat_backend.gsplat_status()[1]}")
    from gsplatloc.evaluation.evaluate import evaluate
    from gsplatloc.localize import Localizer
    from gsplatloc.mapping import TrainConfig, build_map

    monkeypatch.setenv(ENV, backend)
    assert rasterize_mod.resolve_backend("auto", "cuda") == backend
    torch.manual_seed(0)
    cfg = TrainConfig(iterations=400, render_side=256, feature_side=256, device="cuda")
    gm = build_map(room_scene, cfg, out=tmp_path / "map", progress=False)
    loc = Localizer(gm, device="cuda")
    report = evaluate(loc, room_scene, ("coarse", "base", "fine"), progress=False)
    v = report["variants"]
    print(backend, {k: (b["median_translation_cm"], b["median_rotation_deg"], b["timing_s"]["total"])
                    for k, b in v.items()})
    for name, b in v.items():
        assert b["num_localized"] == b["num_queries"], (name, b["num_localized"])
    assert v["coarse"]["median_translation_cm"] < 12.0
    assert v["base"]["median_translation_cm"] < 5.0 and v["fine"]["median_translation_cm"] < 5.0
