"""Error budget of a map: where each centimetre of localization error comes from.

    .venv/bin/python benchmarks/error_budget.py SCENE [--map MAP] [--work DIR] [--queries-in-map]
                                               [--iterations N] [--perturb-cm C] [--perturb-deg D]

SCENE is a scene folder (any layout) or 'generated'. Without --map the map is built
with the CPU defaults into WORK/map (and reused when it is already there). Prints ONE
JSON line; per-query rows go to WORK/error_budget.json. For every query:

- ``coarse_*``: the error of Coarse's matching + one PnP-RANSAC (no hypotheses, no
  verification), against the Gaussians' own features and, when the map has them, its
  landmarks (with and without the ratio test);
- ``base_from_gt`` / ``fine_from_gt``: Base and Fine started FROM THE GROUND-TRUTH
  POSE: how far the map itself pulls a perfect pose away (the map's bias);
- ``base_from_perturbed``: Base from the ground truth moved by --perturb-cm (scene
  units x 100, default 3) and rotated by --perturb-deg (default 1) in a random direction
  (the basin of the warp);
- ``depth_rel_error``: median |rendered depth - depth of the scene's points| / depth
  over the scene's 3D points (SfM / depth points) visible in the query at the
  ground-truth pose (alpha > 0.5); ``depth_signed_error``: the median of the signed
  (rendered - points) / depth (negative: the map's surfaces lie in front of the points);
- ``coarse_inliers_within_1px`` / ``_3px``: the share of Coarse's PnP inliers whose
  map point projects, at the ground-truth pose, within 1 (3) px of its keypoint at
  640 px (the precision of what Coarse matches against).
- ``query_psnr`` / ``query_psnr_aligned``: the map's render at each query's ground-truth
  pose against its image (mean dB; aligned: after a gain and bias per channel, the
  query's exposure factored out), at the localizer's resolution.

``--queries-in-map`` builds the map (WORK/map_with_queries) with the query frames among
its mapping frames, at their ground-truth poses (the scene's 3D points stay those of the
mapping frames): a ceiling, not a result. What its queries score is what the same
settings reach on views they were fitted to, so it bounds what held-out views can
reach (PSNR) and shows how far Base and Fine move from the ground truth on a map made
for that very image (``map_frames`` in the line: the map's own mapping-frame count).
Errors in cm (scene units x 100) and degrees; medians over the queries in the line.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _common import work_and_scene

from gsplatloc.evaluation.metrics import pose_error
from gsplatloc.features import image_to_tensor
from gsplatloc.geometry import rotation_from_axis_angle
from gsplatloc.localize import Localizer, LocalizerConfig
from gsplatloc.localize.pnp import solve_pnp
from gsplatloc.mapping import GaussianMap, build_map, cpu_or_gpu_defaults
from gsplatloc.mapping.losses import psnr_and_aligned
from gsplatloc.util import write_json
from gsplatloc.util.constants import REFERENCE_SIDE_PX


def _med(xs):
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return round(statistics.median(xs), 4) if xs else None


def coarse_precision(loc: Localizer, img: np.ndarray, frame) -> dict:
    """Coarse with match bookkeeping: error, inliers, and the share of inliers whose map
    point reprojects at the true pose within 1 / 3 px (at 640 px) of its keypoint."""
    image, K, _ = loc._prepare(img, frame.camera.K, loc.config.max_side)
    H, W = image.shape[:2]
    kp = loc.extractor.keypoints(image_to_tensor(image, loc.device), loc.config.top_k)
    p2, p3 = loc.correspondences(kp)
    res = solve_pnp(p2, p3, K, W, H, loc._coarse_pnp)
    out = {"matches": len(p2), "inliers": int(res.num_inliers)}
    if res.success:
        out["error_cm"], out["error_deg"] = (v for v in pose_error(res.R, res.t, frame.R, frame.t))
        out["error_cm"] *= 100
        inl = res.inliers
        Xc = p3[inl] @ frame.R.T + frame.t
        uv = (Xc @ K.T)[:, :2] / Xc[:, 2:]
        px = np.linalg.norm(uv - p2[inl], axis=1) * (REFERENCE_SIDE_PX / max(W, H))
        out["within_1px"] = float((px < 1).mean()) if len(px) else None
        out["within_3px"] = float((px < 3).mean()) if len(px) else None
    return out


def gt_render(loc: Localizer, frame):
    """(camera at the localizer's max_side, the map's render there at ``frame``'s
    ground-truth pose): what depth_error and render_psnr compare."""
    cam = frame.camera.with_max_side(loc.config.max_side)
    return cam, loc._render(frame.R, frame.t, cam.K, cam.width, cam.height, features=False)


def depth_error(scene, frame, cam, out) -> tuple[float | None, float | None]:
    """Median absolute and median signed relative error of the rendered depth at the
    scene's points seen by ``frame`` (None, None where fewer than 10 are seen)."""
    if scene.points is None or len(scene.points) == 0:
        return None, None
    Xc = scene.points @ frame.R.T + frame.t
    z = Xc[:, 2]
    uv = (Xc @ cam.K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    ui, vi = uv[ok, 0].astype(int), uv[ok, 1].astype(int)
    d = out.depth.cpu().numpy()[vi, ui]
    a = out.alpha.cpu().numpy()[vi, ui]
    zz = z[ok]
    # only the surface the render shows: points much farther than the render are occluded
    vis = (a > 0.5) & (d > 0) & (zz < 1.5 * d)
    if vis.sum() < 10:
        return None, None
    rel = (d[vis] - zz[vis]) / zz[vis]
    return float(np.median(np.abs(rel))), float(np.median(rel))


def render_psnr(frame, cam, out) -> tuple[float, float]:
    """(PSNR, aligned PSNR) in dB of the map's render ``out`` at ``frame``'s ground-truth
    pose against its image at ``cam``'s size (what the build reports for its query views,
    computed here for any map: also one built with the queries in it)."""
    img = frame.with_max_side(max(cam.width, cam.height)).load_image()
    image = torch.from_numpy(img).to(out.rgb).reshape(-1, 3) / 255.0
    return psnr_and_aligned(out.rgb.clamp(0, 1).reshape(-1, 3), image)


def refine_from(loc: Localizer, img, frame, R, t, variant: str) -> tuple[float, float]:
    r = loc.localize(img, frame.camera.K, variant=variant, prior=(R, t))
    dt, dr = pose_error(r.R, r.t, frame.R, frame.t)
    return 100 * dt, dr


def perturbed(frame, cm: float, deg: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth moved by ``cm`` (scene units x 100) and rotated by ``deg``."""
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    C = frame.center + d / np.linalg.norm(d) * cm / 100.0
    dR = rotation_from_axis_angle(a / np.linalg.norm(a) * np.radians(deg))
    R = dR @ frame.R
    return R, -R @ C


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--map", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--perturb-cm", type=float, default=3.0)
    ap.add_argument("--perturb-deg", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--queries-in-map", action="store_true",
                    help="build the map with the query frames among its mapping frames (a ceiling)")
    args = ap.parse_args(argv)
    work, scene = work_and_scene(args.scene, args.work, "gsplatloc-budget-", args.seed)
    map_dir = args.map or work / ("map_with_queries" if args.queries_in_map else "map")
    build_s = None
    if not (map_dir / "map.ply").is_file():
        cfg = cpu_or_gpu_defaults("cpu")
        if args.iterations:
            cfg = dataclasses.replace(cfg, iterations=args.iterations)
        t0 = time.time()
        train_scene = scene
        if args.queries_in_map:  # the queries trained on at their ground-truth poses
            train_scene = dataclasses.replace(scene, mapping=scene.mapping + scene.queries, queries=[])
        build_map(train_scene, cfg, out=map_dir, resume=True)
        build_s = round(time.time() - t0, 1)
    gm = GaussianMap.load(map_dir)
    locs = {"gaussians": Localizer(gm, "cpu", LocalizerConfig(coarse_targets="gaussians"))}
    if gm.landmarks is not None:
        locs["landmarks"] = Localizer(gm, "cpu", LocalizerConfig(coarse_targets="landmarks"))
        locs["landmarks_no_ratio"] = Localizer(gm, "cpu", LocalizerConfig(coarse_targets="landmarks", ratio=None))
    rng = np.random.default_rng(args.seed)
    rows = []
    for f in scene.queries:
        img = f.load_image()
        row = {"name": f.name}
        for k, loc in locs.items():
            row[f"coarse_{k}"] = coarse_precision(loc, img, f)
        loc = locs["gaussians"]
        row["base_from_gt"] = refine_from(loc, img, f, f.R, f.t, "base")
        row["fine_from_gt"] = refine_from(loc, img, f, f.R, f.t, "fine")
        row["base_from_perturbed"] = refine_from(loc, img, f, *perturbed(f, args.perturb_cm, args.perturb_deg, rng),
                                                 "base")
        cam, out = gt_render(loc, f)
        row["depth_rel_error"], row["depth_signed_error"] = depth_error(scene, f, cam, out)
        row["psnr"], row["psnr_aligned"] = render_psnr(f, cam, out)
        rows.append(row)
    line = {"scene": scene.name, "map": str(map_dir), "num_gaussians": len(gm),
            "num_landmarks": len(gm.landmarks) if gm.landmarks is not None else 0, "build_s": build_s,
            "map_frames": gm.meta.get("training", {}).get("num_mapping_frames"),
            "query_psnr": round(float(np.mean([r["psnr"] for r in rows])), 3),
            "query_psnr_aligned": round(float(np.mean([r["psnr_aligned"] for r in rows])), 3),
            "perturbation": {"cm": args.perturb_cm, "deg": args.perturb_deg}, "num_queries": len(rows)}
    for k in locs:
        c = [r[f"coarse_{k}"] for r in rows]
        line[f"coarse_{k}"] = {"median_cm": _med([x.get("error_cm", np.inf) for x in c]),
                               "median_deg": _med([x.get("error_deg", np.inf) for x in c]),
                               "localized": sum("error_cm" in x for x in c),
                               "inliers_within_1px": _med([x.get("within_1px") for x in c]),
                               "inliers_within_3px": _med([x.get("within_3px") for x in c]),
                               "median_inliers": _med([x["inliers"] for x in c])}
    for k in ("base_from_gt", "fine_from_gt", "base_from_perturbed"):
        line[k] = {"median_cm": _med([r[k][0] for r in rows]), "median_deg": _med([r[k][1] for r in rows])}
    line["depth_rel_error"] = _med([r["depth_rel_error"] for r in rows])
    line["depth_signed_error"] = _med([r["depth_signed_error"] for r in rows])
    write_json({"summary": line, "queries": rows}, work / "error_budget.json")
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
