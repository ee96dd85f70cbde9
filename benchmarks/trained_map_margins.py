"""The values behind the trained-map tests' assertions, over several training seeds.

    .venv/bin/python benchmarks/trained_map_margins.py [SEED ...] [--work DIR]

Tests on the generated room (tests/conftest.py: 400 iterations at 256x192) assert medians
of poses localized on a map that one float-rounding change moves by more than some of
their margins. Their limits are taken from several builds: for each seed (default 0-5)
this builds the session map with ``TrainConfig(seed=SEED)`` and prints one JSON line with
what these tests measure: the Coarse / Base / Fine report (tests/localize/test_localize.py),
Fine from the truth moved 5 cm / 1 deg (test_guided.py), Base from a prior 8 cm / 2.5 deg
off (test_localize.py), Coarse against landmarks vs
Gaussians (tests/mapping/test_landmarks.py) and the session walk over real loopback HTTP
(tests/serve/test_serve_sessions.py). Maps are kept under ``--work`` and reused.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path[:0] = [str(TESTS), str(TESTS / "serve"), str(TESTS / "localize")]

from helpers import ROOM, TRAIN, pose_errors  # noqa: E402


def _median(errs: list, k: int) -> float:
    return float(np.median([e[k] for e in errs]))


def _err(res, f) -> tuple[float, float]:
    return pose_errors(res.R, res.t, f.R, f.t) if res.localized else (float("inf"), float("inf"))


def report(loc, scene) -> dict:
    from gsplatloc.evaluation.evaluate import evaluate

    rep = evaluate(loc, scene, ("coarse", "base", "fine"), progress=False)["variants"]
    return {k: {"cm": v["median_translation_cm"], "deg": v["median_rotation_deg"], "localized": v["num_localized"],
                "recall_2cm_2deg": v["recall"]["2cm_2deg"]} for k, v in rep.items()}


def fine_from_perturbed(gm, loc, scene) -> dict:
    from gsplatloc.localize import Localizer, LocalizerConfig
    from test_guided import _perturbed

    rng = np.random.default_rng(0)
    priors = [_perturbed(f, rng) for f in scene.queries]
    feats = Localizer(gm, "cpu", LocalizerConfig(fine_matching="features"))
    out = {}
    for name, lz in (("auto", loc), ("features", feats)):
        e = [_err(lz.localize(f.load_image(), f.camera.K, variant="fine", prior=p), f)
             for f, p in zip(scene.queries, priors)]
        out[name] = {"m": _median(e, 0), "deg": _median(e, 1), "per_query_m": [round(x[0], 4) for x in e]}
    return out


def prior(loc, scene) -> dict:
    """Base from a prior 8 cm / 2.5 deg off (tests/localize/test_localize.py)."""
    from test_localize import prior_refinements

    e = [e1 for _, e1 in prior_refinements(loc, scene)]
    ok = [x for x in e if x is not None]
    return {"per_query_cm": [None if x is None else round(100 * x[0], 3) for x in e],
            "per_query_deg": [None if x is None else round(x[1], 4) for x in e],
            "median_cm": round(100 * _median(ok, 0), 3) if ok else None,
            "median_deg": round(_median(ok, 1), 4) if ok else None}


def coarse_landmarks(gm, scene) -> dict:
    from gsplatloc.features import get_extractor
    from gsplatloc.localize import Localizer, LocalizerConfig
    from gsplatloc.mapping import GaussianMap
    from gsplatloc.mapping.landmarks import build_landmarks

    lm = build_landmarks(gm, scene.mapping, get_extractor("cpu"), feature_side=256, progress=False)
    with_lm = GaussianMap(**gm.tensors(), meta=dict(gm.meta), landmarks=lm)
    out = {}
    for name, cfg in (("landmarks", LocalizerConfig()), ("gaussians", LocalizerConfig(coarse_targets="gaussians"))):
        lz = Localizer(with_lm, "cpu", cfg)
        e = [_err(lz.localize(f.load_image(), f.camera.K, variant="coarse"), f) for f in scene.queries]
        out[name] = {"m": _median(e, 0), "deg": _median(e, 1)}
    return out


def session_walk(loc, scene) -> dict:
    """The walk of test_serve_sessions: 6 frames along the query loop from the first query
    Base localizes within 3 cm, then a jump to another such query and one frame more."""
    import httpx

    import serve_helpers
    from gsplatloc.serve import ServeConfig, ServerThread, create_app
    from serve_helpers import form, response_errors

    good = serve_helpers.base_localized_queries(loc, scene, 0.03)
    if len(good) < 2:
        return {"good_queries": len(good)}
    frames, K, jump = serve_helpers.session_walk(scene, good)

    def post(c, img):
        files, data = form(img, K, session="walk")
        return c.post("/v1/localize", files=files, data=data).json()

    with ServerThread(create_app(loc, ServeConfig(warmup=False))) as srv, \
            httpx.Client(base_url=srv.url, timeout=60.0) as c:
        modes, errs, ncc = [], [], []
        for img, R, t in frames:
            b = post(c, img)
            modes.append(b["session"]["mode"])
            ncc.append([b["session"].get("track_ncc"), b["session"].get("track_threshold")])
            errs.append(response_errors(b, R, t) if b["localized"] else (float("inf"), float("inf")))
        after = []
        if jump is not None:
            for _ in range(2):
                b = post(c, jump.load_image())
                after.append(response_errors(b, jump.R, jump.t)[0] if b["localized"] else float("inf"))
    return {"good_queries": len(good), "modes": modes, "median_m": _median(errs, 0), "median_deg": _median(errs, 1),
            "worst_m": max(e[0] for e in errs), "worst_deg": max(e[1] for e in errs),
            "per_frame": [[round(a, 4), round(b, 3)] for a, b in errs], "track_ncc_threshold": ncc, "jump_m": after}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("seeds", nargs="*", type=int, default=list(range(6)))
    ap.add_argument("--work", default=None, help="folder for the scene and the maps (default: a temporary one)")
    args = ap.parse_args()

    from gsplatloc.data import load_scene
    from gsplatloc.localize import Localizer
    from gsplatloc.mapping import GaussianMap, TrainConfig, build_map
    from gsplatloc.synthetic import make_scene

    work = Path(args.work or tempfile.mkdtemp(prefix="gsplatloc-margins-"))
    work.mkdir(parents=True, exist_ok=True)
    scene_dir = work / "scene"
    scene = load_scene(scene_dir if (scene_dir / "scene.json").is_file() else make_scene(scene_dir, seed=3, **ROOM))
    for seed in args.seeds:
        t0 = time.perf_counter()
        path = work / f"map_seed{seed}"
        gm = GaussianMap.load(path) if (path / "map.json").is_file() else \
            build_map(scene, TrainConfig(**{**TRAIN, "seed": seed}), out=path, progress=False)
        loc = Localizer(gm, device="cpu")
        line = {"seed": seed, "report": report(loc, scene), "fine_from_perturbed": fine_from_perturbed(gm, loc, scene),
                "coarse": coarse_landmarks(gm, scene), "session_walk": session_walk(loc, scene),
                "prior": prior(loc, scene),
                "time_s": round(time.perf_counter() - t0, 1)}
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
