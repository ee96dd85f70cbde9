"""Implementations of the CLI sub-commands (each a few lines over the Python API)."""
from __future__ import annotations

import argparse
import time
from typing import Optional
from pathlib import Path

from ..util import check_writable


def _train_config(args: argparse.Namespace, scene_defaults: bool = True):
    from ..mapping import cpu_or_gpu_defaults

    cfg = cpu_or_gpu_defaults(args.device)
    overrides = {}
    if getattr(args, "iterations", None):
        overrides["iterations"] = args.iterations
    if getattr(args, "max_side", None):
        cfg = cfg.with_max_side(args.max_side)
    if getattr(args, "render_side", None):
        overrides["render_side"] = args.render_side
    # flags named as their TrainConfig field; None = not given (0 and False are values)
    for name in ("depth_weight", "sparse_depth_weight", "opaque_weight", "exposure", "max_gaussians"):
        if getattr(args, name, None) is not None:
            overrides[name] = getattr(args, name)
    overrides["seed"] = getattr(args, "seed", 0)
    import dataclasses

    return dataclasses.replace(cfg, **overrides)


def cmd_make_scene(args: argparse.Namespace) -> int:
    from ..data.writer import check_output_folder
    from ..synthetic import make_scene

    check_output_folder(Path(args.out), args.overwrite, "pass --overwrite or choose another folder")
    check_writable(Path(args.out) / "scene.json", "scene folder")  # makes the folder: make_scene takes an empty one
    t = time.time()
    out = make_scene(args.out, seed=args.seed, overwrite=args.overwrite, textures=args.textures)
    from ..data import load_scene

    print(f"wrote {load_scene(out).summary()} to {out} in {time.time() - t:.1f} s")
    return 0


def cmd_build_map(args: argparse.Namespace) -> int:
    from ..mapping import build_map
    from ..data import load_scene

    check_writable(Path(args.out) / "map.json", "map folder")  # before any work
    options = {"query_every": args.query_every, "test_every": args.query_every} if args.query_every else {}
    scene = load_scene(args.scene, format=args.format, **options)
    if args.init_points is not None:
        from ..data.pointcloud import read_point_cloud

        scene.points, scene.colors = read_point_cloud(args.init_points)
    cfg = _train_config(args)
    print(f"scene: {scene.summary()}")
    print(f"training: {cfg.iterations} iterations, render {cfg.render_side}px, XFeat targets {cfg.feature_side}px, "
          f"device {cfg.device}")
    t = time.time()
    gm = build_map(scene, cfg, out=args.out, resume=not args.no_resume)
    tr = gm.meta.get("training", {})
    q = tr.get("query", {})
    print(f"map: {len(gm)} Gaussians -> {args.out} in {time.time() - t:.0f} s"
          + (f"; query views PSNR {q['psnr']:.2f} dB, feature cosine {q['feature_cosine']:.3f}" if q else ""))
    return 0


def _localizer(map_path: Path, device: str, min_confidence: Optional[float] = None):
    from ..localize import Localizer, LocalizerConfig
    from ..mapping import GaussianMap
    from ..util import resolve_device

    dev = resolve_device(device)
    cfg = LocalizerConfig() if min_confidence is None else LocalizerConfig(min_confidence=min_confidence)
    return Localizer(GaussianMap.load(map_path, device=dev), device=dev, config=cfg)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ..evaluation.evaluate import evaluate, format_table, write_json
    from ..localize import VARIANTS
    from ..data import load_scene

    if args.out is not None:
        check_writable(args.out, "report")
    scene = load_scene(args.scene, format=args.format)
    variants = VARIANTS if args.variant == "all" else (args.variant,)
    if getattr(args, "ray", None):
        from ..distributed.jobs import evaluate_on_ray

        report = evaluate_on_ray(args, scene, variants)
    else:
        report = evaluate(_localizer(args.map, args.device, args.min_confidence), scene, variants,
                          map_path=str(args.map))
    print(format_table(report))
    if args.out is not None:
        write_json(report, args.out)
        print(f"report -> {args.out}")
    return 0


def _query_inputs(args: argparse.Namespace):
    """(name, loader, K-or-None) for a scene folder's queries or for image files."""
    from ..errors import SceneError
    from ..data import load_scene
    from ..data.scene import read_image
    from ..data.intrinsics import intrinsics_for_image

    if len(args.inputs) == 1 and args.inputs[0].is_dir():
        scene = load_scene(args.inputs[0], format=args.format)
        if not scene.queries:
            raise SceneError(f"{args.inputs[0]}: the scene has no query frames (test.txt)")
        return [(f.name, f.load_image, (lambda f=f: f.camera.K)) for f in scene.queries]
    items = []
    for p in args.inputs:
        if p.is_dir():
            raise SceneError(f"{p}: give either one scene folder or image files")
        items.append((p.name, (lambda p=p: read_image(p)),
                      (lambda p=p: intrinsics_for_image(p, args.intrinsics, args.camera, args.exif))))
    return items


def cmd_localize(args: argparse.Namespace) -> int:
    from ..localize.batch import confidence_path, split_results, unlocalized_path, write_confidences, write_poses

    out = Path(args.out)
    check_writable(out, "poses file")  # a run over 1000 images must not fail at its end
    check_writable(unlocalized_path(out), "list of unlocalized queries")
    check_writable(confidence_path(out), "confidence file")
    if getattr(args, "ray", None):
        from ..distributed.jobs import localize_on_ray

        lines, failed, total, results = localize_on_ray(args, _query_inputs)
        write_confidences(out, results, keep_existing=True)  # a re-run keeps the skipped queries' lines
    else:
        items = _query_inputs(args)
        results = _localize_here(args, items)
        lines, failed = split_results(results)
        write_confidences(out, results)
        total = len(items)
    fail_path = write_poses(out, lines, failed)
    print(f"{len(lines)}/{total} localized ({args.variant}) -> {out}"
          + (f"; {len(failed)} not localized -> {fail_path}" if failed else ""))
    return 0 if lines or not total else 1


def _localize_here(args: argparse.Namespace, items) -> list:
    """The results of ``items`` (name, load, get_K) in this process, in their order."""
    from tqdm.auto import tqdm

    from ..localize.batch import localize_query

    loc = _localizer(args.map, args.device, args.min_confidence)
    with tqdm(items, desc="localizing", dynamic_ncols=True) as bar:  # closed before an error is printed
        return [localize_query(loc, name, load, get_K, args.variant) for name, load, get_K in bar]


def cmd_sfm(args: argparse.Namespace) -> int:
    """``gsplatloc sfm INPUT --out SCENE [--fps F] [--query-every K] [--matcher M] [--max-side PX]``."""
    from ..errors import SceneError
    from ..sfm.pipeline import run_sfm

    src = Path(args.input)
    if not src.exists():
        raise SceneError(f"{src}: no such folder or video")
    report = run_sfm(
        src, args.out,
        query_every=getattr(args, "query_every", None),
        matcher=getattr(args, "matcher", "auto") or "auto",
        max_side=getattr(args, "max_side", None),
        fps=float(getattr(args, "fps", 2.0) or 2.0),
        progress=True,
    )
    if report.unregistered:
        print(f"warning: {len(report.unregistered)} of {report.num_images} images did not register "
              f"(listed in {Path(args.out) / 'scene.json'} under sfm.unregistered)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    check_writable(Path(args.out) / "REPORT.json", "demo folder")
    run_demo(args.out, scene_path=args.scene, iterations=args.iterations, max_side=args.max_side,
             device=args.device, seed=args.seed)
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    """``gsplatloc view MAP [--scene S] [--poses P]... [--report R]``: serve until Ctrl-C."""
    from ..viewer import require_viser

    require_viser()  # before loading anything: one line naming the extra to install
    from ..data import load_scene
    from ..util import resolve_device
    from ..viewer.app import Viewer

    scene = load_scene(args.scene, format=args.format) if args.scene is not None else None
    viewer = Viewer(args.map, scene=scene, poses=args.poses, report=args.report, host=args.host, port=args.port,
                    max_splats=args.max_splats, cut=args.cut, max_splat_size=args.max_splat_size,
                    thumbnails=args.thumbnails, device=resolve_device(args.device))
    print(f"viewer: {viewer.url} ({len(viewer.splats)} of {viewer.splats.num_total} Gaussians); Ctrl-C to stop",
          flush=True)
    from ..util.signals import stop_on_signals

    stop_on_signals()  # kill / a service manager closes the server as Ctrl-C does
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    """``gsplatloc serve MAP``: the HTTP service (docs/service.md); needs the serve extra."""
    from ..serve import ServeConfig, require_serve_packages

    require_serve_packages()
    from ..serve import run_server

    cfg = ServeConfig(host=args.host, port=args.port, variant=args.variant, device=args.device,
                      max_queue=args.max_queue, max_image_mb=args.max_image_mb, request_timeout_s=args.timeout,
                      session_ttl_s=args.session_ttl, min_confidence=args.min_confidence)
    if getattr(args, "ray", None):
        from ..distributed import require_ray

        require_ray(serve=True)
        from ..distributed.serve_ray import run_on_ray

        run_on_ray(Path(args.map), cfg, args.ray, args.replicas, args.autoscale, args.threads_per_replica)
        return 0
    run_server(Path(args.map), cfg)
    return 0
