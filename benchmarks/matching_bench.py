"""Benchmark of the localizer's two matching kernels, reference vs compiled: one JSON object.

    .venv/bin/python benchmarks/matching_bench.py [--map MAP] [--reps 9] [--seed 0]

- ``coarse``: :func:`gsplatloc.localize.matching.nearest_neighbours` with the second-best
  similarity (Coarse's ratio test): ``top_k`` query descriptors against every landmark,
  PyTorch (chunked matrix products and top-2) vs the compiled one-pass kernel;
- ``guided``: :func:`gsplatloc.localize.guided.guided_matches`, Fine's pose-guided
  matching of 4096 keypoints against the landmarks projected into a 640 x 360 image, at
  each of Fine's search radii: the cKDTree path vs the compiled grid search.

With ``--map`` (a map built by ``gsplatloc build-map``), the descriptors are the map's
landmarks and, as queries, a random subset of them with noise (so that the sizes and the
descriptor statistics are a real map's); without, random unit vectors of the CPU
defaults' sizes (75k landmarks, 64-D, 1000 queries). Medians over ``--reps`` after a
warm-up, both paths in this process, with the ratio and whether the answers agree.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F


def _median_s(fn, reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return round(statistics.median(ts), 5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--map", default=None)
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from gsplatloc.localize import LocalizerConfig
    from gsplatloc.localize.fine import FINE_LANDMARK_SIMILARITY, FINE_RADIUS_PX, FINE_TOP_K
    from gsplatloc.localize.guided import guided_matches
    from gsplatloc.localize.matching import nearest_neighbours
    from gsplatloc.compiled import cpp_status

    ok, why = cpp_status()
    if not ok:
        raise SystemExit(f"matching_bench: {why}")
    g = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cfg = LocalizerConfig()
    if args.map:
        from gsplatloc.mapping import GaussianMap

        lm = GaussianMap.load(args.map).landmarks
        if lm is None or len(lm) == 0:
            raise SystemExit(f"matching_bench: {args.map} has no landmarks")
        targets = F.normalize(lm.desc.detach().float().cpu(), dim=1)
    else:
        targets = F.normalize(torch.randn(75_000, 64, generator=g), dim=1)
    n, d = targets.shape

    def queries(k: int) -> torch.Tensor:
        pick = torch.randperm(n, generator=g)[:k]
        return F.normalize(targets[pick] + 0.5 * torch.randn(k, d, generator=g) / d ** 0.5, dim=1)

    out = {"source": args.map or "random", "targets": n, "dim": d, "threads": torch.get_num_threads(),
           "cpu": os.cpu_count()}
    q = queries(cfg.top_k)
    a = nearest_neighbours(q, targets, second=True, backend="torch")
    b = nearest_neighbours(q, targets, second=True, backend="cpp")
    t_ref = _median_s(lambda: nearest_neighbours(q, targets, second=True, backend="torch"), args.reps)
    t_cpp = _median_s(lambda: nearest_neighbours(q, targets, second=True, backend="cpp"), args.reps)
    out["coarse"] = {"queries": cfg.top_k, "torch_s": t_ref, "cpp_s": t_cpp, "ratio": round(t_cpp / t_ref, 3),
                     "same_best": float((a[0] == b[0]).float().mean()),
                     "max_abs_diff": float(max((a[1] - b[1]).abs().max(), (a[2] - b[2]).abs().max()))}

    # Fine: the landmarks projected over a 640 x 360 image (about 60 % of them in view)
    m = min(n, 45_000)
    pt_uv = rng.uniform([0, 0], [640, 360], (m, 2))
    pt_desc = targets[:m].contiguous()
    k = FINE_TOP_K
    near = rng.choice(m, k)
    kp_uv = pt_uv[near] + rng.normal(0, 3.0, (k, 2))
    kp_desc = F.normalize(pt_desc[near] + 0.5 * torch.randn(k, d, generator=g) / d ** 0.5, dim=1)
    rows = []
    for radius in FINE_RADIUS_PX:
        kw = dict(radius=float(radius), min_similarity=FINE_LANDMARK_SIMILARITY)
        ra = guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, backend="python", **kw)
        rb = guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, backend="cpp", **kw)
        t_ref = _median_s(lambda: guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, backend="python", **kw), args.reps)
        t_cpp = _median_s(lambda: guided_matches(kp_uv, kp_desc, pt_uv, pt_desc, backend="cpp", **kw), args.reps)
        same = set(zip(ra[0].tolist(), ra[1].tolist())) == set(zip(rb[0].tolist(), rb[1].tolist()))
        rows.append({"radius_px": radius, "python_s": t_ref, "cpp_s": t_cpp, "ratio": round(t_cpp / t_ref, 3),
                     "matches": len(rb[0]), "same_matches": same})
    out["guided"] = {"keypoints": k, "points": m, "radii": rows}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
