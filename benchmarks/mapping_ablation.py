"""Feature initialisation (sample | zero) and feature loss (subset | downsample) on the
generated room: build time, held-out PSNR / feature cosine, and Coarse localization with
each map. One JSON line per setting.

    .venv/bin/python benchmarks/mapping_ablation.py [--work DIR] [--iterations 300,800]

The package trains with descriptors sampled from the XFeat maps of the views seeing each
point and the feature loss on a random pixel subset at full resolution; the alternatives
are patched in here: zero initial descriptors, and the released code's loss (the whole
rendered feature map area-downsampled to the XFeat grid, compared cell by cell).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.nn.functional as F

from gsplatloc.evaluation.evaluate import evaluate
from gsplatloc.localize import Localizer
from gsplatloc.mapping import TrainConfig, build_map
from gsplatloc.data import load_scene
from gsplatloc.synthetic import make_scene


def _downsampled_feature_loss(out, view, pix):
    """The released code's feature loss: rendered features [H,W,64] area-downsampled to the
    XFeat grid [64,h,w] and compared cell by cell (``pix`` is None: every pixel rendered)."""
    h, w = view.xfeat.shape[-2:]
    pred = F.adaptive_avg_pool2d(out.features.permute(2, 0, 1)[None], (h, w))[0]
    return (pred - view.xfeat.float()).abs().mean()


@contextmanager
def variant(init: str, loss: str):
    """Training with the given feature initialisation and loss while inside."""
    from gsplatloc.mapping import build, step, trainer

    patches = []
    if init == "zero":
        patches.append((build, "sample_point_features",
                        lambda points, views: torch.zeros(len(points), 64, device=points.device)))
    if loss == "downsample":
        patches += [(trainer, "sample_feature_pixels", lambda *args: None),
                    (step, "feature_loss", _downsampled_feature_loss)]
    saved = [(module, name, getattr(module, name)) for module, name, _ in patches]
    for module, name, value in patches:
        setattr(module, name, value)
    try:
        yield
    finally:
        for module, name, value in saved:
            setattr(module, name, value)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--iterations", default="300,800")
    ap.add_argument("--max-gaussians", type=int, default=40_000)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="gsplatloc_ablation_"))
    scene_dir = work / "scene"
    if not (scene_dir / "sparse").exists():
        make_scene(scene_dir, seed=0, overwrite=True)
    scene = load_scene(scene_dir)
    its = [int(x) for x in args.iterations.split(",") if x]
    settings = [(i, "sample", "subset") for i in its] + [(i, "zero", "subset") for i in its]
    settings += [(its[-1], "sample", "downsample")]
    for n, init, loss in settings:
        torch.manual_seed(0)
        cfg = TrainConfig(iterations=n, render_side=320, feature_side=640, max_gaussians=args.max_gaussians,
                          device="cpu")
        t0 = time.time()
        with variant(init, loss):
            gm = build_map(scene, cfg, out=work / f"map_{init}_{loss}_{n}", progress=False)
        build_s = time.time() - t0
        coarse = evaluate(Localizer(gm, device="cpu"), scene, ("coarse",), progress=False)["variants"]["coarse"]
        q = gm.meta["training"]["query"]
        print(json.dumps({
            "feature_init": init, "feature_loss": loss, "iterations": n, "build_s": round(build_s, 1),
            "query_psnr": round(q["psnr"], 2), "query_psnr_aligned": round(q.get("psnr_aligned", float("nan")), 2),
            "query_feature_cosine": round(q["feature_cosine"], 4),
            "coarse_cm": round(coarse["median_translation_cm"], 2), "coarse_deg": round(coarse["median_rotation_deg"], 3),
            "localized": coarse["num_localized"], "recall_5cm_5deg": round(coarse["recall"]["5cm_5deg"], 3),
        }), flush=True)


if __name__ == "__main__":
    main()
