"""``gsplatloc`` command line: a thin layer over the Python API (docs/cli.md).

    gsplatloc build-map SCENE --out MAP [--iterations N] [--max-side PX] [--device D] [--seed N]
    gsplatloc localize MAP SCENE|IMAGE... [--variant coarse|base|fine] [--intrinsics fx,fy,cx,cy] --out POSES.txt
    gsplatloc evaluate MAP SCENE [--variant coarse|base|fine|all] [--out REPORT.json]
    gsplatloc demo [--out DIR] [--scene SCENE]
    gsplatloc make-scene OUT [--seed N] [--textures A|B]
    gsplatloc sfm PHOTOS_DIR|VIDEO --out SCENE
    gsplatloc serve MAP [--host H] [--port P] [--variant V] [--max-queue N] [--max-image-mb M]
    gsplatloc localize|evaluate ... --ray local|ADDRESS [--workers N] [--threads-per-worker T]
    gsplatloc serve MAP --ray [ADDRESS] [--replicas N | --autoscale MIN:MAX] [--threads-per-replica T]
    gsplatloc view MAP [--scene SCENE] [--poses [VARIANT=]POSES.txt] [--report REPORT.json] [--port 8080]

Bad input prints one line ``error: ...`` and exits with status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

from ..errors import GsplatlocError

VARIANTS = ("coarse", "base", "fine")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _autoscale(text: str) -> tuple[int, int]:
    lo, sep, hi = text.partition(":")
    try:
        lo_i, hi_i = int(lo), int(hi)
    except ValueError:
        lo_i = hi_i = -1
    if not sep or lo_i < 0 or hi_i < max(lo_i, 1):
        raise argparse.ArgumentTypeError(f"expected MIN:MAX with 0 <= MIN <= MAX and MAX >= 1, got {text!r}")
    return lo_i, hi_i


def _add_ray_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("on a Ray cluster (extra gsplatloc[ray]; docs/cli.md, On a Ray cluster)")
    g.add_argument("--ray", default=None, metavar="local|ADDRESS",
                   help="run on Ray: 'local' starts a cluster on this machine; else ray.init's address "
                        "(auto, ray://HOST:10001)")
    g.add_argument("--workers", type=_positive_int, default=None,
                   help="localizer actors (default: the cluster's CPUs / --threads-per-worker)")
    g.add_argument("--threads-per-worker", type=_positive_int, default=None,
                   help="torch / OpenMP threads and CPUs of each actor (default: the cluster's CPUs / --workers, "
                        "else 1)")


def _add_scene_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", default=None,
                   help="scene layout (default: auto-detect): colmap, 7scenes, cambridge, tum, nerf, images")


def build_parser() -> argparse.ArgumentParser:
    """The ``gsplatloc`` parser: one ``_add_<command>`` function per sub-command."""
    parser = argparse.ArgumentParser(prog="gsplatloc", description="Visual localization with 3D Gaussian Splatting.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")
    _add_build_map(sub)
    _add_localize(sub)
    _add_evaluate(sub)
    _add_demo(sub)
    _add_make_scene(sub)
    _add_sfm(sub)
    _add_view(sub)
    _add_serve(sub)
    return parser


def _unit_float(text: str) -> float:
    """A number in [0, 1] (argparse type)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text}")
    return v


def _add_build_map(sub) -> None:
    p = sub.add_parser("build-map", help="train a Feature-3DGS map of a scene (or a folder of photos)")
    p.add_argument("scene", type=Path, help="scene folder (any supported layout) or a folder of plain photos")
    p.add_argument("--out", type=Path, required=True, help="map folder to write (map.ply, map.json)")
    p.add_argument("--iterations", type=_positive_int, default=None, help="training steps (CPU default 2000; GPU 15000)")
    p.add_argument("--max-side", type=_positive_int, default=None,
                   help="resize images so the longer side is at most PX (default 640)")
    p.add_argument("--render-side", type=_positive_int, default=None,
                   help="training render resolution, longer side (default 640, at most --max-side)")
    p.add_argument("--max-gaussians", type=_positive_int, default=None,
                   help="Gaussian budget of the densification (CPU default 80000; GPU 1000000)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--depth-weight", type=float, default=None, help="L1 depth supervision weight (RGB-D scenes)")
    p.add_argument("--sparse-depth-weight", type=float, default=None,
                   help="relative-depth supervision weight at the scene's 3D points (SfM points)")
    p.add_argument("--opaque-weight", type=float, default=None,
                   help="weight of an L1 loss on (1 - rendered alpha): opaque surfaces (0 = off)")
    p.add_argument("--exposure", action=argparse.BooleanOptionalAction, default=None,
                   help="learn a colour gain and bias per mapping image (auto-exposure cameras)")
    p.add_argument("--init-points", type=Path, default=None, help="initial point cloud (.ply/.pcd) in the scene's frame")
    p.add_argument("--query-every", type=_positive_int, default=None,
                   help="photo folders: hold every K-th image out as a query")
    p.add_argument("--no-resume", action="store_true", help="ignore a checkpoint left by an interrupted run")
    _add_scene_options(p)


def _add_localize(sub) -> None:
    p = sub.add_parser("localize", help="estimate 6-DoF poses of query images against a map")
    p.add_argument("map", type=Path)
    p.add_argument("inputs", type=Path, nargs="+", help="a scene folder (its query frames) or image files")
    p.add_argument("--variant", choices=VARIANTS, default="base")
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy in pixels of the given images (COLMAP convention)")
    p.add_argument("--camera", type=Path, default=None, help="COLMAP cameras.txt giving the images' intrinsics")
    p.add_argument("--exif", action="store_true", help="take the focal length from EXIF (approximate)")
    p.add_argument("--out", type=Path, required=True, help="poses file: name qw qx qy qz tx ty tz (world-to-camera)")
    p.add_argument("--device", default="auto")
    p.add_argument("--min-confidence", type=_unit_float, default=None, metavar="C",
                   help="a pose counts as localized when its confidence (0..1) is at least C "
                        "(default: the localizer's, docs/api.md#confidence)")
    _add_scene_options(p)
    _add_ray_options(p)


def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="localize a scene's query frames and compare with ground truth")
    p.add_argument("map", type=Path)
    p.add_argument("scene", type=Path)
    p.add_argument("--variant", choices=VARIANTS + ("all",), default="all")
    p.add_argument("--out", type=Path, default=None, help="report JSON (docs/report.md)")
    p.add_argument("--device", default="auto")
    p.add_argument("--min-confidence", type=_unit_float, default=None, metavar="C",
                   help="a pose counts as localized when its confidence (0..1) is at least C "
                        "(default: the localizer's, docs/api.md#confidence)")
    _add_scene_options(p)
    _add_ray_options(p)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="generate the embedded room, build its map, localize, report and plot")
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.add_argument("--scene", type=Path, default=None, help="run on this scene instead of the generated room")
    p.add_argument("--iterations", type=_positive_int, default=None)
    p.add_argument("--max-side", type=_positive_int, default=None)
    p.add_argument("--device", default="auto")
    p.add_argument("--seed", type=int, default=0)


def _add_make_scene(sub) -> None:
    p = sub.add_parser("make-scene", help="write the generated photo-textured room as a canonical scene")
    p.add_argument("out", type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--textures", choices=("A", "B"), default="A",
                   help="photo texture set: A (the default room) or B (no photo in common with A)")
    p.add_argument("--overwrite", action="store_true")


def _add_sfm(sub) -> None:
    p = sub.add_parser("sfm", help="structure from motion: a canonical scene from plain photos or a video")
    p.add_argument("input", type=Path, help="folder of images, or a video file")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--fps", type=float, default=2.0, help="video: frames per second to extract")
    p.add_argument("--query-every", type=_positive_int, default=None, help="hold every K-th image out as a query")
    p.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"), default="auto")
    p.add_argument("--max-side", type=_positive_int, default=None)


def _add_view(sub) -> None:
    p = sub.add_parser("view", help="interactive 3D viewer of a map, its cameras and estimates (docs/viewer.md)")
    p.add_argument("map", type=Path)
    p.add_argument("--scene", type=Path, default=None, help="scene: mapping cameras, query ground truth and images")
    p.add_argument("--poses", action="append", default=None, metavar="[VARIANT=]POSES.txt",
                   help="estimates (name qw qx qy qz tx ty tz, world-to-camera); repeat for several variants")
    p.add_argument("--report", type=Path, default=None, help="report JSON of `gsplatloc evaluate` (per-query numbers)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=_positive_int, default=8080)
    p.add_argument("--max-splats", type=_positive_int, default=300_000,
                   help="level of detail: at most N Gaussians, the most visible (default 300000)")
    p.add_argument("--cut", type=float, default=1.0, help="hide Gaussians above this fraction of the height (0..1)")
    p.add_argument("--max-splat-size", type=float, default=98.0, metavar="PERCENTILE",
                   help="hide Gaussians whose largest axis is above this percentile of all (0..100; default 98, "
                        "100: none): the few large background splats")
    p.add_argument("--thumbnails", action="store_true", help="show the cameras' images on their frusta")
    p.add_argument("--device", default="cpu", help="device for the query panel's renders")
    _add_scene_options(p)


def _add_serve(sub) -> None:
    p = sub.add_parser("serve", help="localization as an HTTP service (docs/service.md)")
    p.add_argument("map", type=Path)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--variant", choices=VARIANTS, default="base", help="variant of requests that name none")
    p.add_argument("--device", default="auto")
    p.add_argument("--max-queue", type=_positive_int, default=8, help="requests waiting for the worker; more: 503")
    p.add_argument("--max-image-mb", type=float, default=20.0, help="larger uploads are refused (413)")
    p.add_argument("--timeout", type=float, default=30.0, help="per-request time limit in seconds (504)")
    p.add_argument("--session-ttl", type=float, default=60.0, help="seconds a tracking session lives unseen")
    p.add_argument("--min-confidence", type=_unit_float, default=None, metavar="C",
                   help="a pose counts as localized when its confidence (0..1) is at least C "
                        "(default: the localizer's, docs/api.md#confidence)")
    g = p.add_argument_group("on Ray Serve (extra gsplatloc[ray]; docs/service.md#scaling-out)")
    g.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="serve with Ray Serve replicas; ADDRESS as ray.init takes it (default: a local cluster)")
    scale = g.add_mutually_exclusive_group()
    scale.add_argument("--replicas", type=_positive_int, default=None, help="fixed number of replicas (default 1)")
    scale.add_argument("--autoscale", type=_autoscale, default=None, metavar="MIN:MAX",
                       help="Serve's autoscaling between MIN and MAX replicas")
    g.add_argument("--threads-per-replica", type=_positive_int, default=None,
                   help="torch threads and CPUs of each replica (default: the cluster's CPUs / replicas)")


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from .. import __version__

        print(__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    try:
        from . import commands

        return int(getattr(commands, "cmd_" + args.command.replace("-", "_"))(args) or 0)
    except GsplatlocError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
