"""Tests of gsplatloc.render.rasterize against a slow per-pixel reference.

The reference below projects every Gaussian and composites every pixel front to back
with a literal transcription of the 3DGS / gsplat per-pixel loop (skip alpha < 1/255,
clamp at 0.99, stop before the transmittance would reach 1e-4, only Gaussians whose
3-sigma tile rectangle holds the pixel's tile). It is written in differentiable torch
ops, so autograd through it also serves as a reference for the analytic backward pass.
"""
from __future__ import annotations

import importlib
import math
import subprocess
import sys

import pytest
import torch

from gsplatloc.render import RenderOutput, eval_sh, rasterize

composite_mod = importlib.import_module("gsplatloc.render.composite")
rasterize_mod = importlib.import_module("gsplatloc.render.rasterize")  # not the function
compiled_mod = importlib.import_module("gsplatloc.compiled")  # the extension's loader

TILE = 16


@pytest.fixture(autouse=True)
def _torch_backend(monkeypatch):
    """These are tests of the PyTorch backend: "auto" on CPU tensors resolves to it here
    (the compiled backend has its own tests, tests/test_render_cpp.py)."""
    monkeypatch.setattr(rasterize_mod, "cpp_status",
                        lambda: (False, "test_render.py tests the PyTorch backend"))


# --------------------------------------------------------------------------- reference


def _quat_to_rot(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return torch.stack([
        torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], dim=1)


def _ref_sh(deg: int, sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real SH (3DGS basis): written out for degrees 0..1; higher degrees use the
    package's eval_sh, whose constants test_sh_basis checks."""
    if deg <= 1:
        d = dirs / dirs.norm(dim=-1, keepdim=True)
        out = 0.28209479177387814 * sh[:, 0]
        if deg == 1:
            c1 = 0.4886025119029199
            out = out + c1 * (-d[:, 1:2] * sh[:, 1] + d[:, 2:3] * sh[:, 2] - d[:, 0:1] * sh[:, 3])
        return out
    return eval_sh(deg, sh, dirs)


def reference_render(means, quats, scales, opacities, colors, viewmat, K, W, H,
                     features=None, background=None, sh_degree=None, near=0.01, far=1e10,
                     eps2d=0.3, stats=None):
    """Slow reference: per-pixel sequential compositing over all Gaussians by depth."""
    dt, dev = means.dtype, means.device
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = (R @ means.T).T + t
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    front = (z > near) & (z < far)
    zs = torch.where(front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # 3DGS clamp of the tangents: 1.3 x half-fov around the principal point
    lxp = (W - cx) / fx + 0.3 * 0.5 * W / fx
    lxn = cx / fx + 0.3 * 0.5 * W / fx
    lyp = (H - cy) / fy + 0.3 * 0.5 * H / fy
    lyn = cy / fy + 0.3 * 0.5 * H / fy
    txc = torch.clamp(x / zs, -lxn, lxp) * zs
    tyc = torch.clamp(y / zs, -lyn, lyp) * zs
    n = means.shape[0]
    J = torch.zeros(n, 2, 3, dtype=dt, device=dev)
    J[:, 0, 0] = fx / zs
    J[:, 0, 2] = -fx * txc / zs ** 2
    J[:, 1, 1] = fy / zs
    J[:, 1, 2] = -fy * tyc / zs ** 2
    Rq = _quat_to_rot(quats)
    S2 = torch.diag_embed(scales ** 2)
    cov_w = Rq @ S2 @ Rq.transpose(1, 2)
    cov2 = J @ (R @ cov_w @ R.T) @ J.transpose(1, 2)
    cov2 = cov2 + eps2d * torch.eye(2, dtype=dt, device=dev)
    det = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] * cov2[:, 1, 0]
    ok = front & (det > 0)
    dets = torch.where(ok, det, torch.ones_like(det))
    ca = cov2[:, 1, 1] / dets
    cb = -cov2[:, 0, 1] / dets
    cc = cov2[:, 0, 0] / dets
    mu = torch.where(front[:, None], torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1),
                     torch.zeros(n, 2, dtype=dt, device=dev))
    with torch.no_grad():
        mid = 0.5 * (cov2[:, 0, 0] + cov2[:, 1, 1])
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        rad = torch.ceil(3 * torch.sqrt(lam))
        inside = ((mu[:, 0] + rad > 0) & (mu[:, 0] - rad < W)
                  & (mu[:, 1] + rad > 0) & (mu[:, 1] - rad < H))
        vis = ok & inside & (rad > 0)
        rad = torch.where(vis, rad, torch.zeros_like(rad))

    if sh_degree is not None:
        centre = -(R.T @ t)
        rgb = torch.clamp(_ref_sh(sh_degree, colors, means - centre) + 0.5, min=0)
    else:
        rgb = colors

    tx_n = (W + TILE - 1) // TILE
    ty_n = (H + TILE - 1) // TILE
    vv, uu = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev),
                            indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    px, py = uu.to(dt) + 0.5, vv.to(dt) + 0.5
    tile_x, tile_y = uu // TILE, vv // TILE
    T = torch.ones(H * W, dtype=dt, device=dev)
    done = torch.zeros(H * W, dtype=torch.bool, device=dev)
    C = torch.zeros(H * W, 3, dtype=dt, device=dev)
    Dz = torch.zeros(H * W, dtype=dt, device=dev)
    D = 0 if features is None else features.shape[1]
    F = torch.zeros(H * W, D, dtype=dt, device=dev)
    n_stop = n_clamp = 0
    for i in torch.argsort(z).tolist():
        if not bool(vis[i]):
            continue
        r = float(rad[i])
        mx, my = float(mu[i, 0].detach()), float(mu[i, 1].detach())
        x0 = min(max(math.floor((mx - r) / TILE), 0), tx_n)
        x1 = min(max(math.ceil((mx + r) / TILE), 0), tx_n)
        y0 = min(max(math.floor((my - r) / TILE), 0), ty_n)
        y1 = min(max(math.ceil((my + r) / TILE), 0), ty_n)
        in_rect = (tile_x >= x0) & (tile_x < x1) & (tile_y >= y0) & (tile_y < y1)
        dx = mu[i, 0] - px
        dy = mu[i, 1] - py
        sigma = 0.5 * (ca[i] * dx * dx + cc[i] * dy * dy) + cb[i] * dx * dy
        raw = opacities[i] * torch.exp(-sigma)
        alpha = torch.clamp(raw, max=0.99)
        use = in_rect & ~done & (sigma >= 0) & (alpha >= 1.0 / 255.0)
        next_t = T * (1 - alpha)
        stop = use & (next_t <= 1e-4)
        done = done | stop
        use = use & ~stop
        n_stop += int(stop.sum())
        n_clamp += int((use & (raw > 0.99)).sum())
        w = torch.where(use, alpha * T, torch.zeros_like(T))
        C = C + w[:, None] * rgb[i]
        Dz = Dz + w * z[i]
        if D:
            F = F + w[:, None] * features[i]
        T = torch.where(use, next_t, T)
    if stats is not None:
        stats["stops"] = n_stop
        stats["clamps"] = n_clamp
    alpha_img = 1 - T
    if background is not None:
        C = C + T[:, None] * background
    depth = torch.where(alpha_img > 0, Dz / torch.clamp(alpha_img, min=1e-30),
                        torch.zeros_like(Dz))
    return dict(rgb=C.view(H, W, 3), depth=depth.view(H, W), alpha=alpha_img.view(H, W),
                features=None if features is None else F.view(H, W, D),
                radii=rad.to(torch.int32), visible=vis, means2d=mu)


# --------------------------------------------------------------------------- scenes


def _rot(ax: float, ay: float, az: float, dtype) -> torch.Tensor:
    cx_, sx = math.cos(ax), math.sin(ax)
    cy_, sy = math.cos(ay), math.sin(ay)
    cz, sz = math.cos(az), math.sin(az)
    rx = torch.tensor([[1, 0, 0], [0, cx_, -sx], [0, sx, cx_]], dtype=dtype)
    ry = torch.tensor([[cy_, 0, sy], [0, 1, 0], [-sy, 0, cy_]], dtype=dtype)
    rz = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=dtype)
    return rz @ ry @ rx


def make_scene(n, W, H, seed=0, dtype=torch.float64, D=5, sh_degree=None, behind=0):
    """Random Gaussians in front of a random camera: a few px to tens of px on screen,
    some opaque (to exercise the 0.99 clamp and the early stop), some outside the
    image, ``behind`` of them behind the camera."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=dtype)

    f = 0.9 * max(W, H)
    K = torch.tensor([[f, 0, 0.52 * W], [0, 1.05 * f, 0.47 * H], [0, 0, 1]], dtype=dtype)
    R = _rot(0.1 * seed, -0.2, 0.05 * seed, dtype)
    t = torch.tensor([0.3, -0.2, 0.5], dtype=dtype)
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, :3], viewmat[:3, 3] = R, t
    z = u(n, lo=1.5, hi=6.0)
    px = u(n, lo=-0.15 * W, hi=1.15 * W)
    py = u(n, lo=-0.15 * H, hi=1.15 * H)
    if behind:
        z[:behind] = -z[:behind]
    cam = torch.stack([(px - K[0, 2]) / K[0, 0] * z.abs(), (py - K[1, 2]) / K[1, 1] * z.abs(),
                       z], -1)
    means = (cam - t) @ R  # R^T (x - t)
    sigma_px = torch.exp(u(n, 3, lo=math.log(0.3), hi=math.log(8.0)))
    scales = sigma_px * z.abs()[:, None] / f
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    opac = u(n, lo=0.02, hi=1.0)
    opaque = torch.rand(n, generator=g) < 0.2
    opac[opaque] = 1.0
    scales[opaque] *= 2.0
    if sh_degree is None:
        colors = u(n, 3)
    else:
        colors = 0.5 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype)
    feats = torch.randn(n, D, generator=g, dtype=dtype)
    bg = torch.tensor([0.1, 0.5, 0.9], dtype=dtype)
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                viewmat=viewmat, K=K, width=W, height=H, features=feats, background=bg)


def _render(scene, **kw):
    s = dict(scene)
    return rasterize(s.pop("means"), s.pop("quats"), s.pop("scales"), s.pop("opacities"),
                     s.pop("colors"), s.pop("viewmat"), s.pop("K"), s.pop("width"),
                     s.pop("height"), features=s.pop("features"),
                     background=s.pop("background"), **kw)


def _reference(scene, **kw):
    s = dict(scene)
    return reference_render(s.pop("means"), s.pop("quats"), s.pop("scales"),
                            s.pop("opacities"), s.pop("colors"), s.pop("viewmat"), s.pop("K"),
                            s.pop("width"), s.pop("height"), features=s.pop("features"),
                            background=s.pop("background"), **kw)


def _maxdiff(a, b) -> float:
    return float((a - b).abs().max()) if a.numel() else 0.0


# --------------------------------------------------------------------------- forward


@pytest.mark.parametrize("W,H,n,seed", [(16, 16, 60, 0), (37, 23, 150, 1), (64, 48, 300, 2),
                                        (70, 45, 400, 3)])
def test_matches_reference(W, H, n, seed):
    scene = make_scene(n, W, H, seed=seed, behind=5)
    out = _render(scene)
    stats: dict = {}
    ref = _reference(scene, stats=stats)
    assert isinstance(out, RenderOutput)
    assert out.rgb.shape == (H, W, 3) and out.depth.shape == (H, W)
    assert out.alpha.shape == (H, W) and out.features.shape == (H, W, 5)
    for key in ("rgb", "depth", "alpha", "features"):
        assert _maxdiff(getattr(out, key), ref[key]) < 1e-4, key
    assert torch.equal(out.visible, ref["visible"])
    assert torch.equal(out.radii, ref["radii"])
    vis = ref["visible"]
    assert _maxdiff(out.means2d[vis], ref["means2d"][vis]) < 1e-8
    if n >= 300:  # the dense scenes exercise the early stop and the clamp
        assert stats["stops"] > 0 and stats["clamps"] > 0


def test_matches_reference_float32():
    scene = make_scene(400, 70, 45, seed=4)
    s32 = {k: (v.float() if torch.is_tensor(v) else v) for k, v in scene.items()}
    out = _render(s32)
    ref = _reference({k: (v.double() if torch.is_tensor(v) else v) for k, v in s32.items()})
    for key in ("rgb", "depth", "alpha", "features"):
        d = (getattr(out, key).double() - ref[key]).abs().flatten()
        # float32 rounding can flip a 1/255 or 1e-4 cut for a rare pixel: allow a few
        assert float((d > 1e-4).double().mean()) < 2e-3, key
        assert float(d.median()) < 1e-5, key


@pytest.mark.parametrize("deg", [0, 1, 2, 3])
def test_sh_matches_reference(deg):
    scene = make_scene(120, 40, 30, seed=10 + deg, sh_degree=deg)
    out = _render(scene, sh_degree=deg)
    ref = _reference(scene, sh_degree=deg)
    assert _maxdiff(out.rgb, ref["rgb"]) < 1e-4


def test_sh_basis():
    """eval_sh: the 3DGS basis is orthonormal on the sphere; degree 1 is (-y, z, -x)."""
    g = torch.Generator().manual_seed(0)
    dirs = torch.randn(200000, 3, generator=g, dtype=torch.float64)
    eye = torch.eye(16, dtype=torch.float64)[None].expand(1, 16, 16)
    basis = eval_sh(3, eye.expand(dirs.shape[0], 16, 16), dirs)  # [M,16]
    gram = 4 * math.pi * basis.T @ basis / dirs.shape[0]
    assert _maxdiff(gram, torch.eye(16, dtype=torch.float64)) < 0.03
    d = dirs[:5] / dirs[:5].norm(dim=-1, keepdim=True)
    b1 = eval_sh(1, eye[:, :4, :4].expand(5, 4, 4), dirs[:5])
    c1 = 0.4886025119029199
    assert _maxdiff(b1[:, 1:], c1 * torch.stack([-d[:, 1], d[:, 2], -d[:, 0]], -1)) < 1e-12
    # extra coefficients beyond the degree are ignored
    sh = torch.randn(5, 16, 3, generator=g, dtype=torch.float64)
    assert _maxdiff(eval_sh(1, sh, dirs[:5]), eval_sh(1, sh[:, :4], dirs[:5])) == 0


def test_feature_pixels_subset():
    scene = make_scene(300, 64, 48, seed=5, D=7)
    g = torch.Generator().manual_seed(1)
    pix = torch.randperm(64 * 48, generator=g)[:300]
    pix = torch.cat([pix, pix[:3]])  # duplicates are allowed
    full = _render(scene)
    sub = _render(scene, feature_pixels=pix)
    assert sub.features.shape == (303, 7)
    ref = _reference(scene)
    assert _maxdiff(sub.features, ref["features"].reshape(-1, 7)[pix]) < 1e-4
    assert _maxdiff(sub.rgb, full.rgb) == 0 and _maxdiff(sub.depth, full.depth) == 0

    # gradients: subset compositing == gathering the full feature map
    feats = scene["features"].clone().requires_grad_(True)
    means = scene["means"].clone().requires_grad_(True)
    wgt = torch.randn(303, 7, generator=g, dtype=torch.float64)
    s1 = dict(scene, features=feats, means=means)
    o1 = _render(s1, feature_pixels=pix)
    (o1.features * wgt).sum().backward()
    g1 = feats.grad.clone(), means.grad.clone()
    feats.grad = None
    means.grad = None
    o2 = _render(s1)
    (o2.features.reshape(-1, 7)[pix] * wgt).sum().backward()
    assert _maxdiff(g1[0], feats.grad) < 1e-10
    assert _maxdiff(g1[1], means.grad) < 1e-8


def test_zero_dim_features_and_none():
    scene = make_scene(50, 30, 20, seed=6, D=0)
    out = _render(scene)
    assert out.features.shape == (20, 30, 0)
    out = _render(scene, feature_pixels=torch.arange(10))
    assert out.features.shape == (10, 0)
    out = _render(dict(scene, features=None))
    assert out.features is None


def test_chunking_invariance(monkeypatch):
    """Tiny chunks (one tile each) and the recompute-in-backward path give the same."""
    scene = make_scene(300, 64, 48, seed=7)
    means = scene["means"].clone().requires_grad_(True)
    opac = scene["opacities"].clone().requires_grad_(True)
    s = dict(scene, means=means, opacities=opac)

    def run():
        out = _render(s)
        (out.rgb.sum() + out.depth.sum() + out.features.sum()).backward()
        res = out.rgb.detach().clone(), means.grad.clone(), opac.grad.clone()
        means.grad = None
        opac.grad = None
        return res

    base = run()
    # a second backward through a retained graph recomputes the released weights
    out = _render(s)
    loss = out.rgb.sum() + out.depth.sum() + out.features.sum()
    loss.backward(retain_graph=True)
    first = means.grad.clone()
    means.grad = None
    loss.backward()
    assert _maxdiff(means.grad, first) < 1e-10 and _maxdiff(first, base[1]) < 1e-10
    means.grad = None
    opac.grad = None
    monkeypatch.setattr(rasterize_mod, "_slot_budget", lambda device: 1)
    monkeypatch.setattr(composite_mod, "STORE_BUDGET_BYTES", 0)
    other = run()
    for a, b in zip(base, other):
        assert _maxdiff(a, b) < 1e-10


@pytest.mark.parametrize("block", [16, 4])
def test_block_size_invariance(monkeypatch, block):
    """The compositing block size and the exact culling change no output."""
    scene = make_scene(300, 70, 45, seed=3)
    base = _render(scene)
    monkeypatch.setattr(rasterize_mod, "BLOCK_SIZE", block)
    other = _render(scene)
    for key in ("rgb", "depth", "alpha", "features"):
        assert _maxdiff(getattr(base, key), getattr(other, key)) < 1e-12, key


# --------------------------------------------------------------------------- edge cases


def test_empty_scene_renders_background():
    dt = torch.float64
    z3 = torch.zeros(0, 3, dtype=dt)
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=dt)
    K = torch.tensor([[30.0, 0, 20], [0, 30, 15], [0, 0, 1]], dtype=dt)
    out = rasterize(z3, torch.zeros(0, 4, dtype=dt), z3, torch.zeros(0, dtype=dt), z3,
                    torch.eye(4, dtype=dt), K, 40, 30, features=torch.zeros(0, 4, dtype=dt),
                    background=bg)
    assert torch.equal(out.rgb, bg.expand(30, 40, 3))
    assert torch.equal(out.alpha, torch.zeros(30, 40, dtype=dt))
    assert torch.equal(out.depth, torch.zeros(30, 40, dtype=dt))
    assert out.features.shape == (30, 40, 4) and not out.features.any()
    assert out.radii.shape == (0,) and out.visible.shape == (0,)
    out = rasterize(z3, torch.zeros(0, 4, dtype=dt), z3, torch.zeros(0, dtype=dt), z3,
                    torch.eye(4, dtype=dt), K, 40, 30, features=torch.zeros(0, 4, dtype=dt),
                    feature_pixels=torch.tensor([0, 7, 1199]))
    assert out.features.shape == (3, 4) and not out.features.any()


def test_fully_culled_scene_renders_background():
    scene = make_scene(40, 32, 24, seed=8)
    # everything behind the camera, or beyond the far plane
    means = scene["means"].clone().requires_grad_(True)
    flip = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=torch.float64))
    out = _render(dict(scene, means=means, viewmat=flip @ scene["viewmat"]))
    assert not out.visible.any() and not out.radii.any()
    assert torch.equal(out.rgb, scene["background"].expand(24, 32, 3))
    assert not out.alpha.any() and not out.depth.any()
    out.rgb.sum().backward()
    assert means.grad is not None and torch.isfinite(means.grad).all()
    assert not means.grad.any()
    out = _render(scene, far_plane=1.0)
    assert not out.visible.any()
    assert torch.equal(out.rgb, scene["background"].expand(24, 32, 3))


def test_behind_camera_never_appears():
    scene = make_scene(120, 40, 30, seed=9)
    n_b = 30
    behind = make_scene(n_b, 40, 30, seed=19, behind=n_b)
    # big, opaque Gaussians just behind the camera (and straddling the near plane)
    behind["scales"] = behind["scales"] * 20
    behind["opacities"] = torch.ones(n_b, dtype=torch.float64)
    both = {k: (torch.cat([scene[k], behind[k]]) if k in
                ("means", "quats", "scales", "opacities", "colors", "features") else v)
            for k, v in scene.items()}
    out_a = _render(scene)
    out_b = _render(both)
    assert not out_b.visible[120:].any()
    for key in ("rgb", "depth", "alpha", "features"):
        assert _maxdiff(getattr(out_a, key), getattr(out_b, key)) == 0
    assert torch.isfinite(out_b.means2d).all()


def test_means2d_grad_is_populated():
    scene = make_scene(150, 40, 30, seed=11, behind=10)
    means = scene["means"].clone().requires_grad_(True)
    out = _render(dict(scene, means=means))
    out.means2d.retain_grad()
    out.rgb.sum().backward()
    g = out.means2d.grad
    assert g is not None and g.shape == (150, 2)
    assert g[out.visible].abs().sum(-1).gt(0).float().mean() > 0.5
    assert not g[~out.visible].any()


def test_backend_dispatch(monkeypatch):
    """"auto" on CPU tensors renders with the compiled backend when it builds (the autouse
    fixture's forcing of torch is undone here), as the PyTorch backend does (the float64
    parity tolerance of tests/test_render_cpp.py); without it, with the PyTorch backend."""
    monkeypatch.setattr(rasterize_mod, "cpp_status", compiled_mod.cpp_status)
    monkeypatch.delenv(rasterize_mod.BACKEND_ENV, raising=False)
    calls = []
    composite_cpp = rasterize_mod.composite_cpp
    monkeypatch.setattr(rasterize_mod, "composite_cpp", lambda *a, **k: calls.append(1) or composite_cpp(*a, **k))
    scene = make_scene(30, 20, 20, seed=12)
    b = _render(scene, backend="torch")
    assert not calls
    a = _render(scene, backend="auto")
    if compiled_mod.cpp_status()[0]:
        assert rasterize_mod.resolve_backend("auto", "cpu") == "cpp" and calls
        for key in ("rgb", "depth", "alpha", "features"):
            assert _maxdiff(getattr(a, key), getattr(b, key)) <= 1e-10, key
    else:
        assert rasterize_mod.resolve_backend("auto", "cpu") == "torch" and not calls
        assert torch.equal(a.rgb, b.rgb)
    with pytest.raises(NotImplementedError, match="CUDA.*gsplat"):
        _render(scene, backend="gsplat")
    with pytest.raises(ValueError):
        _render(scene, backend="vulkan")
    code = "import sys, gsplatloc.render; assert 'gsplat' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_shapes_raise():
    scene = make_scene(10, 20, 20, seed=13)
    with pytest.raises(ValueError, match="quats"):
        _render(dict(scene, quats=scene["quats"][:, :3]))
    with pytest.raises(ValueError, match="SH"):
        _render(scene, sh_degree=2)


# --------------------------------------------------------------------------- gradients


def _tiny_scene(seed=0):
    """Few large Gaussians covering a 2x2-tile image: every pixel gets alpha well above
    1/255, no clamp, transmittance far from 1e-4, every rect covers all tiles."""
    dt = torch.float64
    g = torch.Generator().manual_seed(seed)
    W, H = 24, 20
    K = torch.tensor([[40.0, 0, 12.5], [0, 42, 9.5], [0, 0, 1]], dtype=dt)
    viewmat = torch.eye(4, dtype=dt)
    viewmat[:3, :3] = _rot(0.05, -0.03, 0.02, dt)
    viewmat[:3, 3] = torch.tensor([0.05, -0.02, 0.1], dtype=dt)
    n = 4
    z = torch.tensor([2.0, 2.6, 3.1, 3.7], dtype=dt)
    px = torch.tensor([9.0, 15.0, 12.0, 13.5], dtype=dt)
    py = torch.tensor([8.0, 11.0, 12.5, 7.0], dtype=dt)
    cam = torch.stack([(px - 12.5) / 40 * z, (py - 9.5) / 42 * z, z], -1)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    means = (cam - t) @ R
    scales = (torch.rand(n, 3, generator=g, dtype=dt) * 4 + 9) * z[:, None] / 40
    quats = torch.randn(n, 4, generator=g, dtype=dt)
    opac = torch.tensor([0.5, 0.6, 0.4, 0.7], dtype=dt)
    colors = torch.rand(n, 3, generator=g, dtype=dt)
    feats = torch.randn(n, 3, generator=g, dtype=dt)
    bg = torch.tensor([0.3, 0.2, 0.1], dtype=dt)
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                viewmat=viewmat, K=K, width=W, height=H, features=feats, background=bg)


_GRAD_KEYS = ("means", "quats", "scales", "opacities", "colors", "features", "background",
              "viewmat")


def test_gradcheck_all_inputs():
    scene = _tiny_scene()
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in _GRAD_KEYS)

    def fn(*args):
        s = dict(scene, **dict(zip(_GRAD_KEYS, args)))
        o = _render(s)
        return o.rgb, o.features, o.depth, o.alpha

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5,
                                    fast_mode=True)


def test_gradcheck_sh_and_feature_pixels():
    scene = _tiny_scene(1)
    g = torch.Generator().manual_seed(2)
    scene["colors"] = 0.3 * torch.randn(4, 16, 3, generator=g, dtype=torch.float64)
    pix = torch.tensor([0, 5, 30, 100, 250, 479, 300])
    keys = ("means", "colors", "features", "viewmat", "opacities")
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in keys)

    def fn(*args):
        s = dict(scene, **dict(zip(keys, args)))
        o = _render(s, sh_degree=3, feature_pixels=pix)
        return o.rgb, o.features, o.depth

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5,
                                    fast_mode=True)


@pytest.mark.parametrize("seed", [0, 1])
def test_gradients_match_reference_autograd(seed):
    """Analytic backward == autograd through the reference on a scene with stops,
    clamps, skipped alphas and many tiles (identical piecewise-smooth functions)."""
    scene = make_scene(250, 48, 40, seed=20 + seed, D=4, behind=3)
    keys = _GRAD_KEYS
    g = torch.Generator().manual_seed(seed)
    w_rgb = torch.randn(40, 48, 3, generator=g, dtype=torch.float64)
    w_f = torch.randn(40, 48, 4, generator=g, dtype=torch.float64)
    w_d = torch.randn(40, 48, generator=g, dtype=torch.float64)
    w_a = torch.randn(40, 48, generator=g, dtype=torch.float64)

    def grads(render_fn):
        ins = {k: scene[k].clone().requires_grad_(True) for k in keys}
        o = render_fn(dict(scene, **ins))
        o = o if isinstance(o, dict) else o.__dict__
        loss = ((o["rgb"] * w_rgb).sum() + (o["features"] * w_f).sum()
                + (o["depth"] * w_d).sum() + (o["alpha"] * w_a).sum())
        loss.backward()
        return {k: ins[k].grad for k in keys}

    ga = grads(_render)
    gr = grads(_reference)
    for k in keys:
        scale = float(gr[k].abs().max()) + 1e-12
        assert _maxdiff(ga[k], gr[k]) / scale < 1e-8, k


# --------------------------------------------------------------------------- cuda


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_matches_reference_cuda():
    scene = make_scene(300, 64, 48, seed=2, behind=5)
    cuda = {k: (v.cuda() if torch.is_tensor(v) else v) for k, v in scene.items()}
    for k in ("means", "opacities", "features", "viewmat"):
        cuda[k] = cuda[k].clone().requires_grad_(True)
    out = _render(cuda)
    ref = _reference(scene)
    for key in ("rgb", "depth", "alpha", "features"):
        assert _maxdiff(getattr(out, key).cpu(), ref[key]) < 1e-4, key
    out.means2d.retain_grad()
    (out.rgb.sum() + out.features.sum()).backward()
    assert out.means2d.grad is not None and cuda["viewmat"].grad is not None
    o32 = _render({k: (v.detach().float() if torch.is_tensor(v) else v)
                   for k, v in cuda.items()})
    d = (o32.rgb.double().cpu() - ref["rgb"]).abs()
    assert float((d > 1e-4).double().mean()) < 2e-3
