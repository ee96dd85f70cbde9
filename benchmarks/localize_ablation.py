"""Localizer settings side by side on one map: the figures behind the Fine choices.

    .venv/bin/python benchmarks/localize_ablation.py SCENE MAP [CONFIG_JSON ...]

Each CONFIG_JSON is a dict of LocalizerConfig fields (``warp`` and ``pnp`` as dicts of
WarpConfig / PnPConfig fields), plus an optional ``"variants"`` list (default coarse, base, fine), e.g.
``'{"fine_warp": "off"}' '{"fine_mean_with_base": false}'``;
none = the defaults. Prints one JSON line per config: per variant the median translation
(cm = scene units x 100), median rotation (deg), localized count and median seconds per
query, and per query (translation cm and rotation deg of each variant, Fine's aligned-render PSNR when the
warp gate ran).
"""
from __future__ import annotations

import argparse
import json
import statistics

import numpy as np

from gsplatloc.data import load_scene
from gsplatloc.evaluation.metrics import pose_error
from gsplatloc.localize import Localizer, LocalizerConfig
from gsplatloc.localize.pnp import PnPConfig
from gsplatloc.localize.warp import WarpConfig
from gsplatloc.mapping import GaussianMap


def run_config(gm: GaussianMap, scene, images: list, cfg: dict) -> dict:
    cfg = dict(cfg)
    variants = tuple(cfg.pop("variants", ("coarse", "base", "fine")))
    try:
        if "warp" in cfg:
            cfg["warp"] = WarpConfig(**cfg["warp"])
        if "pnp" in cfg:
            cfg["pnp"] = PnPConfig(**cfg["pnp"])
        config = LocalizerConfig(**cfg)
    except TypeError as e:  # an unknown field
        raise SystemExit(f"localize_ablation: {e}") from None
    loc = Localizer(gm, config=config)
    errs = {v: [] for v in variants}
    times = {v: [] for v in variants}
    per_query = []
    for f, img in zip(scene.queries, images):
        rs = loc.localize_variants(img, f.camera.K, variants, name=f.name)
        row = {"name": f.name}
        for v, r in rs.items():
            dt, dr = pose_error(r.R, r.t, f.R, f.t) if r.localized else (float("inf"), float("inf"))
            errs[v].append((100 * dt, dr))
            times[v].append(r.timing.get("total", 0.0))
            row[v] = round(100 * dt, 3)
            row[v + "_deg"] = round(dr, 3)
        if "fine" in rs and "warp_psnr" in rs["fine"].diagnostics:
            row["fine_warp_psnr"] = round(rs["fine"].diagnostics["warp_psnr"], 2)
        per_query.append(row)
    out = {}
    for v in variants:
        e = np.array(errs[v])
        out[v] = {"median_cm": round(float(np.median(e[:, 0])), 3), "median_deg": round(float(np.median(e[:, 1])), 3),
                  "localized": int(np.isfinite(e[:, 0]).sum()), "median_s": round(statistics.median(times[v]), 3)}
    return {"variants": out, "per_query": per_query}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("map")
    ap.add_argument("configs", nargs="*", help="LocalizerConfig fields as JSON objects")
    args = ap.parse_args()
    scene = load_scene(args.scene)
    gm = GaussianMap.load(args.map)
    images = [f.load_image() for f in scene.queries]
    for text in args.configs or ["{}"]:
        cfg = json.loads(text)
        print(json.dumps({"scene": scene.name, "map": args.map, "config": cfg, **run_config(gm, scene, images, cfg)}),
              flush=True)


if __name__ == "__main__":
    main()
