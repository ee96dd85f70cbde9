"""``gsplatloc demo``: the main job on the embedded scene (or any scene).

Generates the photo-textured room (exact metric ground truth), builds its map on the
CPU (or CUDA), localizes every query with Coarse, Base and Fine, prints the results
table and writes into OUT: scene/ (when generated), map/, REPORT.json and figures.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..errors import GsplatlocError
from ..util import to_jsonable

#: the demo's CPU settings: the whole demo in under 5 minutes on a 2-core machine
DEMO_CPU = dict(iterations=2000, render_side=320, feature_side=640, max_gaussians=60_000)
#: queries (evenly spaced) of the accuracy-vs-iteration figure's Adam curve
ADAM_CURVE_QUERIES = 8


def _stage(msg: str, t0: float) -> float:
    now = time.time()
    print(f"[{now - t0:6.1f}s] {msg}", flush=True)
    return now


def run_demo(out: Path, scene_path: Optional[Path] = None, iterations: Optional[int] = None,
             max_side: Optional[int] = None, device: str = "auto", seed: int = 0, progress: bool = True,
             scene_options: Optional[dict] = None, adam_curve: bool = True) -> dict:
    """Run the demo; returns the report dict (also written to OUT/REPORT.json)."""
    from ..evaluation.evaluate import evaluate, format_table, write_json
    from ..localize import Localizer, VARIANTS
    from ..mapping import build_map

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    scene = _demo_scene(out, scene_path, seed, scene_options)
    t0 = _stage(f"scene: {'generated ' if scene_path is None else ''}{scene.summary()}", t_start)
    cfg = _demo_config(device, iterations, max_side, seed)
    if scene_path is None:
        # the generated room is rendered with one fixed exposure (colour is a function of the
        # surface point only): the per-view exposure model has nothing to explain there and
        # would fit noise instead
        cfg = dataclasses.replace(cfg, exposure=False)
    print(f"         mapping settings: {cfg.iterations} iterations, renders {cfg.render_side}px, XFeat targets "
          f"{cfg.feature_side}px, at most {cfg.max_gaussians} Gaussians, "
          f"exposure model {'on' if cfg.exposure else 'off'}, device {cfg.device}"
          + (" (the demo's CPU settings, for 5 minutes on 2 cores; the build-map defaults make better maps)"
             if cfg.device == "cpu" else ""))
    map_dir = out / "map"
    gm = build_map(scene, cfg, out=map_dir, progress=progress)
    q = gm.meta["training"].get("query", {})
    t0 = _stage(f"map: {len(gm)} Gaussians, query-view PSNR {q.get('psnr', float('nan')):.2f} dB, feature cosine "
                f"{q.get('feature_cosine', float('nan')):.3f} -> {map_dir}", t0)
    loc = Localizer(gm, device=cfg.device)
    report, results = evaluate(loc, scene, VARIANTS, map_path=str(map_dir), progress=progress, record=True,
                               return_results=True)
    report["settings"] = {"mapping": gm.meta["training"], "localizer": to_jsonable(loc.config)}
    t0 = _stage("localized every query with coarse, base and fine", t0)
    print(format_table(report))
    figs = _demo_figures(loc, scene, gm, report, results, out, adam_curve)
    report["figures"] = {k: str(v.name) for k, v in figs.items()}
    write_json(report, out / "REPORT.json")
    t0 = _stage(f"figures: {', '.join(p.name for p in figs.values())}", t0)
    b = report["variants"]
    print("summary: " + "; ".join(
        f"{v} {b[v]['median_translation_cm']:.2f} cm / {b[v]['median_rotation_deg']:.3f} deg "
        f"({b[v]['num_localized']}/{b[v]['num_queries']})" for v in VARIANTS)
          + f"; total {time.time() - t_start:.0f} s -> {out}")
    return report


def _demo_scene(out: Path, scene_path: Optional[Path], seed: int, scene_options: Optional[dict]):
    """The scene to run on: ``scene_path``, or the generated room in OUT/scene (made
    again when missing or generated with another seed); it must have queries."""
    from ..data import load_scene
    from ..synthetic import make_scene

    if scene_path is None:
        scene_dir = out / "scene"
        try:
            same = json.loads((scene_dir / "scene.json").read_text()).get("seed") == seed
        except (OSError, ValueError):
            same = False
        if not (same and (scene_dir / "sparse").exists()) or scene_options:
            make_scene(scene_dir, seed=seed, overwrite=True, **(scene_options or {}))
        scene_path = scene_dir
    scene = load_scene(scene_path)
    if not scene.queries:
        raise GsplatlocError(f"{scene.root}: the scene has no query frames (test.txt)")
    return scene


def _demo_config(device: str, iterations: Optional[int], max_side: Optional[int], seed: int):
    """The mapping settings: the device's defaults, the demo's CPU budget, overrides."""
    from ..mapping import cpu_or_gpu_defaults

    cfg = cpu_or_gpu_defaults(device)
    if cfg.device == "cpu":
        cfg = dataclasses.replace(cfg, **DEMO_CPU)
    if iterations:
        cfg = dataclasses.replace(cfg, iterations=iterations)
    if max_side:
        cfg = cfg.with_max_side(max_side)
    return dataclasses.replace(cfg, seed=seed)


def _demo_figures(loc, scene, gm, report: dict, results: dict, out: Path, adam_curve: bool) -> dict:
    """The four figures: error CDF, accuracy vs warp iteration (GN, and the paper's Adam
    from the same coarse poses), the warp at work on one query, a top-down view."""
    from ..evaluation import figures

    figs = {"error_cdf": figures.error_cdf(report, out / "error_cdf.png")}
    frames, base = scene.queries, results["base"]
    starts = [r.diagnostics.get("coarse_pose") if r.localized else None for r in base]
    curves = {"base (Gauss-Newton)": figures.curves_from_histories(
        frames, starts, [r.diagnostics.get("warp_history", []) for r in base])}
    if adam_curve:
        # the paper's Adam runs 250 iterations per query (seconds each on a CPU): on an
        # evenly spaced subset of at most ADAM_CURVE_QUERIES queries
        # (distinct and ascending: at most len(frames) points at least 1 apart)
        pick = np.linspace(0, len(frames) - 1, min(ADAM_CURVE_QUERIES, len(frames))).round().astype(int)
        fr, br = [frames[i] for i in pick], [base[i] for i in pick]
        label = "adam (paper, lr 1e-3)" + (f"; {len(pick)} of {len(frames)} queries" if len(pick) < len(frames) else "")
        curves[label] = figures.curves_from_histories(fr, [starts[i] for i in pick], _adam_histories(loc, fr, br))
    figs["accuracy_vs_iteration"] = figures.accuracy_vs_iteration(curves, out / "accuracy_vs_iteration.png",
                                                                  scene.name)
    figs["warp_refinement"] = _warp_figure(loc, frames, base, out / "warp_refinement.png")
    figs["top_down"] = figures.top_down(gm.means.cpu().numpy(), gm.rgb.cpu().numpy(), frames, results,
                                        out / "top_down.png", title=f"{scene.name}: map and query cameras",
                                        mapping_frames=scene.mapping)
    return figs


def _adam_histories(loc, frames, base) -> list:
    """Per query, the poses of the paper's Adam warp from Base's coarse pose and reference."""
    from ..localize.warp import refine

    wcfg = dataclasses.replace(loc.config.warp, solver="adam", record=True)
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=loc.device)  # noqa: E731
    hist = []
    for f, r in zip(frames, base):
        if not r.localized:
            hist.append([])
            continue
        ref = r.diagnostics["warp_reference"]
        img, K = _query_at(loc, f)
        R0, tt0 = r.diagnostics["coarse_pose"]
        res = refine(T(img) / 255, ref.rgb.clamp(0, 1), ref.depth, ref.alpha, T(K), T(R0), T(tt0), wcfg)
        hist.append([(a.double().cpu().numpy(), b.double().cpu().numpy()) for a, b in res.history])
    return hist


def _query_at(loc, frame):
    img = frame.load_image()
    img, K, _ = loc._prepare(img, frame.camera.K, loc.config.warp_max_side)  # the warp resolution
    return img, K


def _warp_figure(loc, frames, results, path: Path) -> Path:
    """The query with the median coarse error, rendered at the coarse pose and during refinement."""
    from ..evaluation import figures
    from ..evaluation.metrics import pose_error

    cands = [(pose_error(*r.diagnostics["coarse_pose"], f.R, f.t)[0], i) for i, (f, r) in enumerate(zip(frames, results))
             if r.localized and r.diagnostics.get("warp_history")]
    if not cands:
        cands = [(0.0, 0)]
    cands.sort()
    i = cands[len(cands) // 2][1]
    f, r = frames[i], results[i]
    img, K = _query_at(loc, f)
    H, W = img.shape[:2]
    hist = r.diagnostics.get("warp_history", [])
    poses = [("coarse pose", r.diagnostics.get("coarse_pose"))]
    for k in (1, 3, 8):
        if k < len(hist):
            poses.append((f"iteration {k}", hist[k - 1]))
    if r.localized:
        poses.append((f"refined ({len(hist)} it.)", (r.R, r.t)))
    renders = []
    for label, pose in poses:
        if pose is None:
            continue
        dt, dr = pose_error(pose[0], pose[1], f.R, f.t)
        rgb = loc._render(pose[0], pose[1], K, W, H, features=False).rgb.clamp(0, 1).cpu().numpy()
        renders.append((f"{label}: {100 * dt:.2f} cm, {dr:.2f} deg", rgb))
    return figures.warp_at_work(img, renders, path, title=f"warp refinement on {f.name}")
