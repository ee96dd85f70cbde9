"""Time (and profile) training steps on a real scene and map: prints one JSON object.

    .venv/bin/python benchmarks/train_step_bench.py SCENE MAP [--render-side 320] [--steps 20]
                                                     [--profile 10]

The map's Gaussians (e.g. one built by ``gsplatloc build-map``, ~80k with the CPU
defaults) are trained further on the scene's mapping views with the CPU default loss
(RGB L1 + SSIM, features on 1/16 of the pixels, sparse depth), past densification and
with every SH degree active, so every step has the same size: the median step time,
and with ``--profile N`` the top ``torch.profiler`` entries (self CPU ms per step) of N
steps.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene")
    ap.add_argument("map")
    ap.add_argument("--render-side", type=int, default=320)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--profile", type=int, default=0)
    args = ap.parse_args()

    from gsplatloc.data import load_scene
    from gsplatloc.mapping.gaussians import GaussianMap
    from gsplatloc.mapping import TrainConfig
    from gsplatloc.mapping.config import SH_INCREASE_EVERY
    from gsplatloc.mapping.targets import attach_sparse_depth, prepare_views, scene_extent
    from gsplatloc.mapping.trainer import Trainer

    scene = load_scene(args.scene)
    cfg = TrainConfig(render_side=args.render_side, device="cpu").resolved()
    views = prepare_views(scene.mapping, cfg, progress=False, with_depth=False)
    attach_sparse_depth(views, scene.points)
    trainer = Trainer(GaussianMap.load(args.map), views, cfg, scene_extent(scene.mapping))
    # past densification and with every SH degree active: steps of one size
    trainer.step = max(cfg.densify.refine_stop, cfg.sh_degree * SH_INCREASE_EVERY) + 1
    for _ in range(3):  # warm-up (and the extension's build on first use)
        trainer.train_step()
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        trainer.train_step()
        times.append(time.perf_counter() - t0)
    out = {"scene": scene.name, "gaussians": trainer.num_gaussians, "render_side": args.render_side,
           "threads": torch.get_num_threads(), "steps": args.steps,
           "step_s": round(statistics.median(times), 4)}
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.profile):
                trainer.train_step()
        rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:12]
        out["profile_ms_per_step"] = {e.key: round(e.self_cpu_time_total / 1e3 / args.profile, 2) for e in rows}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
