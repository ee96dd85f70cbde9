"""Benchmark of gsplatloc.render.rasterize: prints one JSON object.

    .venv/bin/python benchmarks/render_bench.py [--device cpu|cuda] [--reps 7]
                                                [--backends torch,cpp]

Every scene is run with each backend of ``--backends`` (default on CPU: torch and the
compiled cpp backend; on CUDA: torch and gsplat), each in a fresh worker process, and
reported side by side with the ratio ``cpp / torch`` (or ``gsplat / torch``) of every
time and of the peak memory.

Scenes (D = 64 features): 30k Gaussians at 320x240, 100k at 640x480 and the training
setting of the CPU defaults, 80k at 320x240 (its ``train_*`` figures), spread through
a 3D volume in front of the camera with trained-3DGS-like sizes (log-normal screen
sigma around 1.5 px, anisotropic, a tail of large ones) and opacities. For each scene:

- ``forward_s``: inference render (torch.no_grad), full-resolution 64-D features;
- ``forward_grad_s`` / ``forward_backward_s``: with autograd, full 64-D feature map,
  backward of an L1 loss on rgb, features and depth (the loss is included);
- ``raster_forward_backward_s``: the rasterizer alone, forward and backward from fixed
  output gradients (those of that L1 loss: sign / count), no loss evaluated -- what a
  kernel benchmark measures; the loss costs the same for every backend;
- ``train_*``: the training setting, features composited at ``feature_pixels`` =
  a random 1/16 of the pixels (rgb, depth, alpha at full resolution;
  ``train_raster_*``: without the loss, as above);
- ``peak_mem_mb``: CPU: peak resident set size of a fresh worker process above its
  level just before the first render (Linux VmHWM); CUDA: torch.cuda max allocated;
- statistics of the 16x16 tile lists (the 3-sigma rule), so that the scene's realism
  can be judged, and the slots actually composited (8x8 blocks, exact culling).

Times (``*_s``) are medians over ``--reps`` repetitions after a warm-up; ``*_min_s`` is
the fastest repetition (a shared machine's load shows as a gap between the two; the
1-minute load average before and after the run is reported as well).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

import torch

SCENES = {"30k_320x240": (30_000, 320, 240), "100k_640x480": (100_000, 640, 480),
          "80k_320x240": (80_000, 320, 240)}
FEATURE_DIM = 64


def make_scene(n: int, width: int, height: int, device: str, seed: int = 0) -> dict:
    """Random but trained-scene-like Gaussians in front of a pinhole camera."""
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    # depth: log-uniform in [1, 8] scene units; pixel position: half uniform over the
    # image +-10 %, half in 16 clusters (detailed regions), so that tile lists range
    # from tens to several hundred Gaussians
    z = torch.exp(torch.empty(n).uniform_(0.0, math.log(8.0), generator=g))
    u = torch.empty(n).uniform_(-0.1 * width, 1.1 * width, generator=g)
    v = torch.empty(n).uniform_(-0.1 * height, 1.1 * height, generator=g)
    n_cl = n // 2
    cu = torch.rand(16, generator=g) * width
    cv = torch.rand(16, generator=g) * height
    which = torch.randint(0, 16, (n_cl,), generator=g)
    u[:n_cl] = cu[which] + torch.randn(n_cl, generator=g) * 0.08 * width
    v[:n_cl] = cv[which] + torch.randn(n_cl, generator=g) * 0.08 * width
    means = torch.stack([(u - K[0, 2]) / f * z, (v - K[1, 2]) / f * z, z], -1)
    # screen sigma: log-normal, median 1.2 px (res-scaled), anisotropic per axis
    res = width / 640.0
    sigma = torch.exp(torch.randn(n, 1, generator=g) * 0.6 + math.log(1.4 * res))
    aniso = torch.exp(torch.randn(n, 3, generator=g) * 0.4)
    scales = sigma * aniso * z[:, None] / f
    quats = torch.randn(n, 4, generator=g)
    opac = torch.rand(n, generator=g) ** 0.7
    colors = torch.rand(n, 3, generator=g)
    feats = torch.nn.functional.normalize(torch.randn(n, FEATURE_DIM, generator=g), dim=1)
    scene = dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                 viewmat=torch.eye(4), K=K, features=feats)
    scene = {k: t.to(device) for k, t in scene.items()}
    scene.update(width=width, height=height)
    return scene


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _hwm_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _time(fn, reps: int, device: str) -> list[float]:
    fn()  # warm-up
    _sync(device)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def run_scene(name: str, device: str, reps: int, backend: str = "torch") -> dict:
    from gsplatloc.render import rasterize
    from gsplatloc.render.projection import project_gaussians
    from gsplatloc.render.rasterize import BLOCK_SIZE
    from gsplatloc.render.tiles import plan_tiles

    n, width, height = SCENES[name]
    scene = make_scene(n, width, height, device)
    grad_keys = ("means", "quats", "scales", "opacities", "colors", "features")
    params = {k: scene[k].clone().requires_grad_(True) for k in grad_keys}
    g = torch.Generator().manual_seed(1)
    pix = torch.randperm(width * height, generator=g)[: width * height // 16].to(device)
    if backend == "cpp":  # load the extension before the memory baseline
        from gsplatloc.compiled import cpp_status

        assert cpp_status()[0], cpp_status()[1]
    base_rss = _rss_mb() if device == "cpu" else 0.0
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def render(feature_pixels=None, **p):
        s = dict(scene, **p)
        return rasterize(s["means"], s["quats"], s["scales"], s["opacities"], s["colors"],
                         s["viewmat"], s["K"], width, height, features=s["features"],
                         feature_pixels=feature_pixels, backend=backend)

    def fwd_nograd():
        with torch.no_grad():
            render()

    def fwd_grad(feature_pixels=None):
        return render(feature_pixels, **params)

    # an L1 loss against fixed targets, as in training (dense, contiguous gradients)
    tg = torch.Generator().manual_seed(2)
    t_rgb = torch.rand(height, width, 3, generator=tg).to(device)
    t_depth = (torch.rand(height, width, generator=tg) * 4 + 1).to(device)
    t_feat = torch.randn(height, width, FEATURE_DIM, generator=tg).to(device)
    t_feat_sub = t_feat.reshape(-1, FEATURE_DIM)[pix]

    def fwd_bwd(feature_pixels=None):
        out = render(feature_pixels, **params)
        tf = t_feat if feature_pixels is None else t_feat_sub
        loss = ((out.rgb - t_rgb).abs().mean() + (out.features - tf).abs().mean()
                + 0.1 * (out.depth - t_depth).abs().mean())
        loss.backward()
        for t in params.values():
            t.grad = None

    # the rasterizer alone: backward from fixed output gradients (those of the L1 loss
    # above at a typical point, sign / count), no loss evaluated; the loss itself costs
    # the same for every backend (on CPU about 0.15 s for the 640x480x64 feature image)
    ug = torch.Generator().manual_seed(3)

    def _sign(*shape, scale=1.0):
        n = math.prod(shape)
        return (torch.randint(0, 2, shape, generator=ug) * 2.0 - 1.0).mul_(scale / n).to(device)

    g_rgb, g_depth = _sign(height, width, 3), _sign(height, width, scale=0.1)
    g_feat, g_feat_sub = _sign(height, width, FEATURE_DIM), _sign(pix.numel(), FEATURE_DIM)

    def raster_fwd_bwd(feature_pixels=None):
        out = render(feature_pixels, **params)
        gf = g_feat if feature_pixels is None else g_feat_sub
        torch.autograd.backward([out.rgb, out.features, out.depth], [g_rgb, gf, g_depth])
        for t in params.values():
            t.grad = None

    timed = {
        "forward": fwd_nograd,
        "forward_grad": fwd_grad,
        "forward_backward": fwd_bwd,
        "raster_forward_backward": raster_fwd_bwd,
        "train_forward_grad": lambda: fwd_grad(pix),
        "train_forward_backward": lambda: fwd_bwd(pix),
        "train_raster_forward_backward": lambda: raster_fwd_bwd(pix),
    }
    result: dict = {"backend": backend, "threads": torch.get_num_threads()}
    for key, fn in timed.items():
        times = _time(fn, reps, device)
        result[key + "_s"] = statistics.median(times)
        result[key + "_min_s"] = min(times)
    if device.startswith("cuda"):
        result["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        result["peak_mem_mb"] = _hwm_mb() - base_rss
        result["peak_rss_mb"] = _hwm_mb()

    with torch.no_grad():
        proj = project_gaussians(scene["means"], scene["quats"], scene["scales"],
                                 scene["viewmat"], scene["K"], width, height)
        vis = proj.visible
        plan16 = plan_tiles(proj.means2d[vis], proj.radii[vis], proj.depths[vis], width,
                            height, block=16)
        plan = plan_tiles(proj.means2d[vis], proj.radii[vis], proj.depths[vis], width,
                          height, conics=proj.conics[vis],
                          opacities=scene["opacities"][vis], block=BLOCK_SIZE)
        cf = plan16.list_lengths().double()
        radii = proj.radii[vis].double()
    result["scene"] = {
        "gaussians": n, "width": width, "height": height, "feature_dim": FEATURE_DIM,
        "visible": int(vis.sum()), "feature_pixels": int(pix.numel()),
        "median_radius_px": float(radii.median()),
        "tile_list_mean": round(float(cf.mean()), 1),
        "tile_list_median": float(cf.median()),
        "tile_list_p10": float(torch.quantile(cf, 0.1)),
        "tile_list_p90": float(torch.quantile(cf, 0.9)),
        "tile_list_max": int(cf.max()),
        "tile16_slots_millions": round(plan16.slots / 1e6, 2),
        "composited_slots_millions": round(plan.slots / 1e6, 2),
        "block_size": BLOCK_SIZE,
    }
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in result.items()}


def _ratios(runs: dict, base: str) -> dict:
    """Per backend other than ``base``: that backend's figure / base's, per key."""
    out = {}
    for name, res in runs.items():
        if name == base:
            continue
        out[f"{name}/{base}"] = {
            k: round(v / runs[base][k], 3) for k, v in res.items()
            if isinstance(v, float) and k.endswith(("_s", "_mb")) and runs[base].get(k)}
    return out


def _worker(name: str, args, backend: str, env: dict) -> dict:
    proc = subprocess.run(
        [sys.executable, __file__, "--scene", name, "--device", args.device,
         "--reps", str(args.reps), "--backends", backend], check=True,
        stdout=subprocess.PIPE, text=True, env=env)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--backends", default=None,
                    help="comma-separated render backends, the first is the reference of "
                         "the ratios (default: torch,cpp on CPU, torch,gsplat on CUDA)")
    ap.add_argument("--omp-wait-policy", choices=("default", "passive"), default="default",
                    help="OMP_WAIT_POLICY for the workers; 'passive' avoids the heavy "
                         "slowdown of spinning OpenMP threads on a shared, loaded machine")
    ap.add_argument("--scene", choices=sorted(SCENES), help=argparse.SUPPRESS)
    ap.add_argument("--scenes", default=",".join(SCENES),
                    help="comma-separated scenes (default: all)")
    args = ap.parse_args()
    if args.scene:  # worker: one scene, one backend in a fresh process (clean peak memory)
        print(json.dumps(run_scene(args.scene, args.device, args.reps, args.backends)))
        return
    backends = (args.backends or ("torch,cpp" if args.device == "cpu" else "torch,gsplat"))
    backends = backends.split(",")
    out = {
        "device": args.device if args.device != "cuda" else torch.cuda.get_device_name(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "reps": args.reps,
        "backends": backends,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "omp_wait_policy": args.omp_wait_policy,
    }
    if "cpp" in backends:  # build (or load) once here, so that no worker times a build
        from gsplatloc.compiled import cpp_status

        ok, why = cpp_status()
        out["cpp_status"] = why
        if not ok:
            backends.remove("cpp")
    env = dict(os.environ)
    if args.omp_wait_policy == "passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    for name in args.scenes.split(","):
        runs = {b: _worker(name, args, b, env) for b in backends}
        out[name] = {**runs, "ratios": _ratios(runs, backends[0])}
    out["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
