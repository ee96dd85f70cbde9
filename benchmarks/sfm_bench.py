"""Benchmark of structure from motion on real photos: prints one JSON object per scene.

    .venv/bin/python benchmarks/sfm_bench.py SCENE [SCENE ...] [--out /tmp/gsplatloc_sfm_bench]
                                             [--max-features 8192]

Each SCENE is a posed scene folder (any layout) with an ``images/`` folder of photos. For
each it runs :func:`gsplatloc.sfm.pipeline.run_sfm` on ``SCENE/images`` only
(the photos; the provided model is not used), with the provided ``test.txt`` as the
query list so that the SfM scene has the same mapping / query split as the reference
one, and writes the canonical SfM scene to ``OUT/<scene>`` (kept, so that maps can be
built and localization evaluated on it later).

Fields: ``registered`` / ``images``, ``unregistered``, ``points`` (mapping-only points3D
of the scene) and ``points_sfm`` (SfM model), ``reprojection_error_px`` (SfM model),
``sfm_time_s`` and per-stage times, ``matcher``, and the accuracy of the SfM poses of
all registered images against the provided model after a 7-DoF similarity alignment
(:func:`~gsplatloc.sfm.align.aligned_pose_errors`: gauge rotation from the cameras'
orientations, scale and translation from their centres): ``median_center_error`` in the
reference's units, ``median_center_error_pct`` of the scene size (largest distance
between reference camera centres), ``median_rotation_deg``, and the maxima; also
``focal_ratio``, the SfM focal length over the reference one (both PINHOLE, undistorted).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gsplatloc.data import load_scene  # noqa: E402
from gsplatloc.sfm.align import aligned_pose_errors  # noqa: E402
from gsplatloc.sfm.pipeline import run_sfm  # noqa: E402

def bench_scene(src: Path, out_root: Path, max_features: int, progress: bool) -> dict:
    name = src.resolve().name
    ref = load_scene(src)
    queries = [f.name for f in ref.queries]
    out = out_root / name
    if out.exists():
        shutil.rmtree(out)
    t = time.time()
    with contextlib.redirect_stdout(sys.stderr):  # progress lines on stderr, JSON alone on stdout
        rep = run_sfm(src / "images", out, queries=queries, max_features=max_features, progress=progress, name=name)
    wall = time.time() - t
    sfm = load_scene(out)
    est = {f.name: (f.R, f.t) for f in sfm.frames}
    gt = {f.name: (f.R, f.t) for f in ref.frames}
    err = aligned_pose_errors(est, gt)
    fx_sfm = np.median([f.camera.fx for f in sfm.frames])
    fx_ref = np.median([f.camera.fx for f in ref.frames])
    worst = sorted(zip(err["center_error"], err["names"]), reverse=True)[:3]
    return {
        "scene": name,
        "images": rep.num_images,
        "registered": rep.num_registered,
        "registered_frac": round(rep.num_registered / max(rep.num_images, 1), 4),
        "unregistered": rep.unregistered,
        "mapping": len(sfm.mapping),
        "queries": len(sfm.queries),
        "points": rep.num_points,
        "points_sfm": rep.num_points_sfm,
        "reprojection_error_px": round(rep.mean_reprojection_error, 4),
        "matcher": rep.matcher,
        "matcher_reason": rep.matcher_reason,
        "pairs": rep.num_pairs,
        "verified_pairs": rep.num_verified_pairs,
        "sfm_time_s": round(rep.time_s, 2),
        "wall_s": round(wall, 2),
        "stage_times_s": {k: round(v, 2) for k, v in rep.stage_times.items()},
        "compared": len(err["names"]),
        "median_center_error": round(err["median_center_error"], 5),
        "median_center_error_pct": round(err["median_center_error_pct"], 4),
        "max_center_error_pct": round(100 * err["max_center_error"] / err["scene_size"], 4),
        "median_rotation_deg": round(err["median_rotation_deg"], 4),
        "max_rotation_deg": round(err["max_rotation_deg"], 4),
        "scene_size": round(err["scene_size"], 4),
        "reference_units": ref.units,
        "worst_center": [[n, round(float(e), 5)] for e, n in worst],
        "focal_ratio": round(float(fx_sfm / fx_ref), 5),
        "resolution": [sfm.frames[0].camera.width, sfm.frames[0].camera.height],
        "out": str(out),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", type=Path, nargs="+", help="posed scene folders, each with an images/ folder")
    ap.add_argument("--out", type=Path, default=Path("/tmp/gsplatloc_sfm_bench"))
    ap.add_argument("--max-features", type=int, default=8192)
    ap.add_argument("--quiet", action="store_true", help="no per-stage progress lines (stderr)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for src in args.scenes:
        res = bench_scene(src, args.out, args.max_features, progress=not args.quiet)
        print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
