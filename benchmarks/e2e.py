"""End-to-end benchmark: build a map of SCENE and evaluate Coarse / Base / Fine.

    .venv/bin/python benchmarks/e2e.py SCENE [--work DIR] [--iterations N] [--max-side PX]
                                           [--render-side PX] [--device auto|cpu|cuda]
    .venv/bin/python benchmarks/e2e.py generated     # the embedded generated room

Prints ONE JSON line: scene, device, build time and settings, map size (Gaussians, MB),
query-view PSNR and feature cosine, and per variant the median errors, recalls, number
localized and median seconds per stage. The full report goes to WORK/REPORT.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import torch
from _common import work_and_scene

from gsplatloc.evaluation.evaluate import evaluate, write_json
from gsplatloc.localize import VARIANTS, Localizer
from gsplatloc.mapping import build_map, cpu_or_gpu_defaults


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="scene folder, or 'generated' for the embedded room")
    ap.add_argument("--work", type=Path, default=None, help="where the map and report go (default: a temp dir)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--max-side", type=int, default=None, help="XFeat / query resolution (default 640)")
    ap.add_argument("--render-side", type=int, default=None, help="training render resolution")
    ap.add_argument("--depth-weight", type=float, default=None)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args(argv)

    work, scene = work_and_scene(args.scene, args.work, "gsplatloc-e2e-", args.seed)
    cfg = cpu_or_gpu_defaults(args.device)
    over = {"seed": args.seed}
    if args.iterations:
        over["iterations"] = args.iterations
    if args.max_side:
        over["feature_side"] = args.max_side
        over["render_side"] = min(cfg.render_side, args.max_side)
    if args.render_side:
        over["render_side"] = args.render_side
    if args.depth_weight is not None:
        over["depth_weight"] = args.depth_weight
    cfg = dataclasses.replace(cfg, **over)
    t0 = time.time()
    gm = build_map(scene, cfg, out=work / "map", resume=False)
    build_s = time.time() - t0
    loc = Localizer(gm, device=cfg.device)
    variants = tuple(v for v in args.variants.split(",") if v)
    report = evaluate(loc, scene, variants, map_path=str(work / "map"))
    write_json(report, work / "REPORT.json")
    tr = gm.meta["training"]
    line = {
        "scene": scene.name,
        "device": str(loc.device) + (f" ({torch.cuda.get_device_name()})" if loc.device.type == "cuda" else ""),
        "threads": torch.get_num_threads(),
        "build_s": round(build_s, 1),
        "build_stage_s": tr.get("time_s"),
        "iterations": cfg.iterations, "render_side": cfg.render_side, "feature_side": cfg.feature_side,
        "depth_weight": cfg.depth_weight,
        "num_mapping": len(scene.mapping), "num_query": len(scene.queries),
        "num_gaussians": len(gm),
        "map_mb": round(os.path.getsize(work / "map" / "map.ply") / 2 ** 20, 1),
        "query_psnr": round(tr.get("query", {}).get("psnr", float("nan")), 2),
        "query_psnr_aligned": round(tr.get("query", {}).get("psnr_aligned", float("nan")), 2),
        "query_feature_cosine": round(tr.get("query", {}).get("feature_cosine", float("nan")), 3),
        "train_psnr": round(tr.get("train", {}).get("psnr", float("nan")), 2),
        "variants": {},
        "work": str(work),
    }
    for v, b in report["variants"].items():
        line["variants"][v] = {
            "median_cm": round(b["median_translation_cm"], 3), "median_deg": round(b["median_rotation_deg"], 3),
            "localized": f"{b['num_localized']}/{b['num_queries']}",
            "recall": {k: round(x, 3) for k, x in b["recall"].items()},
            "time_s": {k: round(x, 3) for k, x in b["timing_s"].items()},
        }
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
