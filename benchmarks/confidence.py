"""The pose confidence's pool and fit (gsplatloc/localize/confidence.py).

    # one locked command per map: its own queries (positives), the other scenes' queries and
    # first mapping images, its queries mirrored and half covered, wrong-pose hypotheses
    python benchmarks/confidence.py collect --pool POOL.json --map NAME=MAP=SCENE --other NAME=SCENE ...
    # the fit: coefficients, ROC per scene and pooled, calibration, operating point
    python benchmarks/confidence.py fit --pool POOL.json --out-dir benchmarks/results/cpu

Positives are right when the translation error is below 25 cm and the rotation below
2 deg (metric scenes) or 5 % of the mapping cameras' extent and 2 deg (other units).
The pool (signals, labels, scene) is written as JSON; scenes are weighted equally.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: metric "right": translation (metres) and rotation (degrees) below these
RIGHT_T_M, RIGHT_R_DEG = 0.25, 2.0
#: non-metric scenes: translation below this fraction of the mapping cameras' extent
RIGHT_T_EXTENT = 0.05
#: mapping images of every other scene used as wrong-place negatives
OTHER_MAPPING = 10
#: wrong-pose hypotheses per own query
WRONG_POSES = 2


def _right_threshold(scene) -> float:
    if scene.units == "metres":
        return RIGHT_T_M
    C = np.array([f.center for f in scene.mapping])
    return RIGHT_T_EXTENT * float(np.linalg.norm(C.max(0) - C.min(0)))


def _extra_signals(d: dict, R, t, extent: float) -> dict:
    """Signals measured for the pool only: agreement of the Coarse pose with (R, t) and
    the margin over Coarse's second hypothesis (its inliers over the best's)."""
    from gsplatloc.geometry import camera_center, rotation_angle_deg

    out = {}
    if d.get("coarse_pose") is not None and R is not None:
        Rc, tc = d["coarse_pose"]
        out["agree_t"] = float(np.linalg.norm(camera_center(Rc, tc) - camera_center(R, t)) / extent)
        out["agree_r"] = rotation_angle_deg(Rc, R)
    hyps = d.get("coarse_hypotheses") or []
    out["margin"] = float(sorted((h[1] for h in hyps), reverse=True)[1] / max(1, max(h[1] for h in hyps))) \
        if len(hyps) > 1 else 0.0
    return out


def _record(res, kind: str, variant: str, map_name: str, image_scene: str, label: int, extent: float = 1.0,
            pose=None, **extra) -> dict:
    d = res.diagnostics
    sig = {k: float(v) for k, v in d.get("confidence_signals", {}).items()}
    if sig:
        R, t = pose if pose is not None else (res.R, res.t)
        sig.update(_extra_signals(d, R, t, extent))
    return {"map": map_name, "image_scene": image_scene, "kind": kind, "variant": variant, "label": int(label),
            "solved": bool(sig), "signals": sig, "coarse_ncc": d.get("verify_ncc"),
            "confidence_s": d.get("confidence_s"), **extra}


def _mirror_cover(img: np.ndarray, other: np.ndarray) -> np.ndarray:
    """img [H,W,3] mirrored left-right with its right half covered by ``other`` (resized)."""
    import cv2

    out = np.ascontiguousarray(img[:, ::-1])
    H, W = out.shape[:2]
    out[:, W // 2:] = cv2.resize(other, (W - W // 2, H), interpolation=cv2.INTER_AREA)
    return out


def _pose_distance(a, b) -> tuple[float, float]:
    from gsplatloc.geometry import rotation_angle_deg

    return float(np.linalg.norm(a.center - b.center)), rotation_angle_deg(a.R, b.R)


def collect(args) -> None:
    import torch

    from gsplatloc.data import load_scene
    from gsplatloc.evaluation.metrics import pose_error
    from gsplatloc.localize import Localizer, LocalizerConfig

    torch.manual_seed(0)
    name, map_dir, scene_dir = args.map.split("=")
    scene = load_scene(scene_dir)
    others = [(o.split("=")[0], load_scene(o.split("=")[1])) for o in args.other]
    # verification off so that wrong places still give a pose to score ("today" keeps NCC >= 0.5)
    loc = Localizer(map_dir, device="cpu", config=LocalizerConfig(verify_ncc=-1.0, min_confidence=0.0))
    thr_t = _right_threshold(scene)
    recs = []
    t0 = time.time()
    for f in scene.queries:
        img = f.load_image()
        out = loc.localize_variants(img, f.camera.K, ("coarse", "base", "fine"), name=f.name)
        for v, r in out.items():
            dt, dr = pose_error(r.R, r.t, f.R, f.t) if r.localized else (np.inf, np.inf)
            right = dt < thr_t and dr < RIGHT_R_DEG
            today = r.localized and (r.diagnostics.get("verify_ncc") or -1) >= 0.5
            recs.append(_record(r, "own", v, name, name, right, loc.extent, t_err=float(dt), r_err=float(dr),
                                today_right=bool(today and right)))
        base = out["base"]
        if base.localized and "matches" in base.diagnostics and "roll_quarter_turns" not in base.diagnostics:
            cands = sorted((g for g in scene.mapping if (lambda d: d[0] >= thr_t or d[1] >= RIGHT_R_DEG)(
                _pose_distance(g, f))), key=lambda g: _pose_distance(g, f)[0])
            for g in (cands[:1] + cands[len(cands) // 2:len(cands) // 2 + 1])[:WRONG_POSES]:
                conf, sig = loc.score_pose(img, f.camera.K, g.R, g.t, matches=base.diagnostics["matches"])
                sig = {**{k: float(v) for k, v in sig.items()}, **_extra_signals(base.diagnostics, g.R, g.t, loc.extent)}
                recs.append({"map": name, "image_scene": name, "kind": "wrong_pose", "variant": "base", "label": 0,
                             "solved": True, "signals": sig})
        o_name, o_scene = others[len(recs) % len(others)]
        cover = o_scene.queries[0].load_image()
        r = loc.localize(_mirror_cover(img, cover), f.camera.K, "base", name=f.name)
        recs.append(_record(r, "mirror", "base", name, name, 0, loc.extent))
    print(f"{name}: own queries done in {time.time() - t0:.0f} s", flush=True)
    for o_name, o_scene in others:
        for f in o_scene.queries + o_scene.mapping[:OTHER_MAPPING]:
            out = loc.localize_variants(f.load_image(), f.camera.K, ("coarse", "base"), name=f.name)
            for v, r in out.items():
                recs.append(_record(r, "other_place", v, name, o_name, 0, loc.extent))
        print(f"{name}: {o_name} done in {time.time() - t0:.0f} s", flush=True)
    pool = json.loads(Path(args.pool).read_text()) if Path(args.pool).exists() else {"records": []}
    pool["records"] = [r for r in pool["records"] if r["map"] != name] + recs
    tmp = Path(args.pool).with_suffix(".tmp")
    tmp.write_text(json.dumps(pool, indent=1))
    os.replace(tmp, args.pool)
    print(f"{name}: {len(recs)} records -> {args.pool}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--pool", required=True)
    c.add_argument("--map", required=True, help="NAME=MAP_DIR=SCENE_DIR")
    c.add_argument("--other", action="append", required=True, help="NAME=SCENE_DIR of another place")
    f = sub.add_parser("fit")
    f.add_argument("--pool", required=True)
    f.add_argument("--out-dir", default="benchmarks/results/cpu")
    f.add_argument("--model", default="match", help="the model whose figures are drawn (confidence_fit.MODELS)")
    args = ap.parse_args()
    if args.cmd == "collect":
        collect(args)
    else:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from confidence_fit import fit  # benchmarks/confidence_fit.py

        fit(args)


if __name__ == "__main__":
    main()
