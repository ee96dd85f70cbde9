"""The values behind the trained-map tests' assertions, over builds of the test map.

    .venv/bin/python benchmarks/trained_map_margins.py [SEED ...] [--targets T ...] [--threads N ...]
        [--work DIR] [--out FILE.json]
    .venv/bin/python benchmarks/trained_map_margins.py --summary [--out FILE.json]

Tests on the generated room (tests/conftest.py: 400 iterations at 256x192) assert medians
of poses localized on a map that one float-rounding change moves by more than some of
their margins, so their limits are taken from a spread of builds: every combination of
training seed (default 0-2), compiled CPU path (``GSPLATLOC_CPU_TARGET``, default every one
this CPU runs) and thread count (default 1 and 2) builds the session map with
``TrainConfig(seed=SEED)`` in its own process and records one JSON line of what these tests
measure: the Coarse / Base / Fine report (tests/localize/test_localize.py), Fine from the
truth moved 5 cm / 1 deg (test_guided.py), Base from a prior 8 cm / 2.5 deg off and a query
of other intrinsics (test_localize.py), Coarse against landmarks vs Gaussians
(tests/mapping/test_landmarks.py), JPEG queries (tests/serve/test_serve_api.py) and the
session walk over real loopback HTTP (tests/serve/test_serve_sessions.py). ``--out``
(default benchmarks/results/cpu/trained_map_margins.json) holds one line per combination, a
rerun replaces its line; ``--summary`` prints the minimum and maximum of every value over
the file's lines and writes them beside it (``..._summary.json``). Maps are kept under
``--work`` and reused; ``--only PART`` measures one part again on them, into their lines.
Each combination takes about a minute on 2 cores (one locked command per seed and target).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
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
    out = {k: {"cm": v["median_translation_cm"], "deg": v["median_rotation_deg"], "localized": v["num_localized"],
               "recall_2cm_2deg": v["recall"]["2cm_2deg"], "recall_10cm_5deg": v["recall"]["10cm_5deg"]}
           for k, v in rep.items()}
    c = out["coarse"]["cm"]
    out["ratios"] = {"base_over_coarse": out["base"]["cm"] / c, "fine_over_coarse": out["fine"]["cm"] / c}
    return out


def other_intrinsics(loc, scene) -> dict:
    """Base on query 2 and on its off-centre crop zoomed 1.3x with its own K
    (test_localize.py::test_query_with_other_intrinsics): (m, deg) each."""
    import cv2

    f = scene.queries[2]
    img = f.load_image()
    H, W = img.shape[:2]
    x0, y0, x1, y1 = 20, 12, W - 28, H - 20
    crop = img[y0:y1, x0:x1]
    zoom = cv2.resize(crop, (round(crop.shape[1] * 1.3), round(crop.shape[0] * 1.3)), interpolation=cv2.INTER_LINEAR)
    K = f.camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    K[0] *= zoom.shape[1] / crop.shape[1]
    K[1] *= zoom.shape[0] / crop.shape[0]
    base = _err(loc.localize(img, f.camera.K, variant="base"), f)
    other = _err(loc.localize(zoom, K, variant="base"), f)
    wrong = loc.localize(zoom, f.camera.K, variant="base")  # the original K for the zoomed crop
    return {"base_m": base[0], "base_deg": base[1], "other_m": other[0], "other_deg": other[1],
            "wrong_m": _err(wrong, f)[0] if wrong.localized else None}


def served_base(loc, good: list) -> dict:
    """Base on the well-localized queries (test_serve_api.py): the fewest PnP inliers, the
    worst rotation, and the first one from a prior 6.2 cm / 1.7 deg off (m, deg)."""
    from gsplatloc.geometry import rotation_from_axis_angle

    if not good:
        return {}
    res = [loc.localize(f.load_image(), f.camera.K, variant="base") for f in good]
    f = good[0]
    R0 = rotation_from_axis_angle(np.array([0.0, 0.03, 0.0])) @ f.R
    t0 = -R0 @ (f.center + np.array([0.05, -0.03, 0.02]))
    e = _err(loc.localize(f.load_image(), f.camera.K, variant="base", prior=(R0, t0)), f)
    deg = [_err(r, g)[1] for r, g in zip(res, good)]
    return {"min_inliers": min(r.num_inliers for r in res), "worst_deg": max(deg), "first_two_worst_deg": max(deg[:2]),
            "prior_m": e[0], "prior_deg": e[1]}


def jpeg_variants(loc, scene, good: list) -> dict:
    """Coarse and Fine on the second well-localized query as a quality-95 JPEG
    (test_serve_api.py::test_jpeg_and_variants): (m, deg) each."""
    import io

    from PIL import Image

    if len(good) < 2:
        return {}
    f = good[1]
    buf = io.BytesIO()
    Image.fromarray(f.load_image()).save(buf, "JPEG", quality=95)
    img = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    out = {}
    for variant in ("coarse", "fine"):
        e = _err(loc.localize(img, f.camera.K, variant=variant), f)
        out[variant] = {"m": e[0], "deg": e[1]}
    return out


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
    """Base from a prior 8 cm / 2.5 deg off (tests/localize/test_localize.py): per query and
    median errors, and the worst end / start ratio of translation and rotation."""
    from test_localize import prior_refinements

    pairs = prior_refinements(loc, scene)
    e = [e1 for _, e1 in pairs]
    ok = [x for x in e if x is not None]
    ratios = [(x[0] / s0[0], x[1] / s0[1]) if x else (float("inf"), float("inf")) for s0, x in pairs]
    return {"per_query_cm": [None if x is None else round(100 * x[0], 3) for x in e],
            "per_query_deg": [None if x is None else round(x[1], 4) for x in e],
            "worst_cm": round(100 * max(x[0] for x in ok), 3) if ok else None,
            "worst_deg": round(max(x[1] for x in ok), 4) if ok else None,
            "worst_t_over_start": max(r[0] for r in ratios), "worst_r_over_start": max(r[1] for r in ratios),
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
            ncc.append([b["session"].get("track_confidence"), b["session"].get("track_threshold")])
            errs.append(response_errors(b, R, t) if b["localized"] else (float("inf"), float("inf")))
        after = []
        if jump is not None:
            for _ in range(2):
                b = post(c, jump.load_image())
                after.append(list(response_errors(b, jump.R, jump.t)) if b["localized"] else [float("inf")] * 2)
    return {"good_queries": len(good), "modes": modes, "median_m": _median(errs, 0), "median_deg": _median(errs, 1),
            "worst_m": max(e[0] for e in errs), "worst_deg": max(e[1] for e in errs),
            "per_frame": [[round(a, 4), round(b, 3)] for a, b in errs], "track_confidence_threshold": ncc,
            "jump_relocalized": after[:1], "jump_tracked": after[1:]}


DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "cpu" / "trained_map_margins.json"


def measure(seed: int, work: Path, only: str | None = None) -> dict:
    """Build (or load) the session map of ``seed`` in this process's CPU path and thread count
    and measure what the tests assert (``only``: that one part, on a map already built)."""
    from gsplatloc.data import load_scene
    from gsplatloc.localize import Localizer
    from gsplatloc.mapping import GaussianMap, TrainConfig, build_map
    from gsplatloc.synthetic import make_scene
    from serve_helpers import base_localized_queries

    import torch

    from gsplatloc.compiled import current_target

    scene_dir = work / "scene"
    scene = load_scene(scene_dir if (scene_dir / "scene.json").is_file() else make_scene(scene_dir, seed=3, **ROOM))
    t0 = time.perf_counter()
    path = work / f"map_seed{seed}_{current_target()}_t{torch.get_num_threads()}"
    torch.manual_seed(seed)
    gm = GaussianMap.load(path) if (path / "map.json").is_file() else \
        build_map(scene, TrainConfig(**{**TRAIN, "seed": seed}), out=path, progress=False)
    loc = Localizer(gm, device="cpu")
    good = base_localized_queries(loc, scene, 0.03)
    if only == "served_base":
        return {"served_base": served_base(loc, good)}
    if only == "other_intrinsics":
        return {"other_intrinsics": other_intrinsics(loc, scene)}
    return {"report": report(loc, scene), "fine_from_perturbed": fine_from_perturbed(gm, loc, scene),
            "coarse": coarse_landmarks(gm, scene), "session_walk": session_walk(loc, scene),
            "prior": prior(loc, scene), "other_intrinsics": other_intrinsics(loc, scene),
            "good_queries": len(good), "jpeg": jpeg_variants(loc, scene, good), "served_base": served_base(loc, good),
            "time_s": round(time.perf_counter() - t0, 1)}


def _leaves(d, prefix: str = "") -> dict:
    """{dotted key: number} of a nested record's numeric leaves (lists: their worst entry)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_leaves(v, key + "."))
        elif isinstance(v, bool) or v is None:
            continue
        elif isinstance(v, (int, float)):
            out[key] = float(v)
        elif isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            out[key + ".max"] = float(max(v))
        elif isinstance(v, list) and v and all(isinstance(x, list) and x and all(isinstance(y, (int, float))
                                                                                  for y in x) for x in v):  # (m, deg) rows
            for j in range(min(len(x) for x in v)):
                out[f"{key}[{j}].max"] = float(max(x[j] for x in v))
    return out


def derived(v: dict) -> dict:
    """The relations the tests assert between values of one build."""
    r, c = v["report"], v["coarse"]
    return {"base_deg_over_coarse": r["base"]["deg"] / r["coarse"]["deg"],
            "fine_deg_over_coarse": r["fine"]["deg"] / r["coarse"]["deg"],
            "landmarks_over_gaussians_m": c["landmarks"]["m"] / c["gaussians"]["m"]}


def summary(lines: list[dict]) -> dict:
    """{value: [min, max]} over the combinations' records."""
    keys: dict = {}
    for line in lines:
        for k, v in _leaves({**line["values"], "derived": derived(line["values"])}).items():
            keys.setdefault(k, []).append(v)
    return {k: [min(v), max(v)] for k, v in sorted(keys.items())}


def _write_json(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _record(out: Path, line: dict) -> list[dict]:
    """Replace the line of the same combination in ``out`` (JSON lines) or append it."""
    key = (line["seed"], line["target"], line["threads"])
    lines = [json.loads(x) for x in out.read_text().splitlines() if x.strip()] if out.is_file() else []
    lines = [x for x in lines if (x["seed"], x["target"], x["threads"]) != key] + [line]
    lines.sort(key=lambda x: (x["seed"], x["target"], x["threads"]))
    _write_json(out, "".join(json.dumps(x) + "\n" for x in lines))
    return lines


def run_combination(seed: int, target: str, threads: int, work: Path, only: str | None = None) -> dict:
    """One combination in a fresh process: its CPU path and thread count are per process."""
    env = {**os.environ, "GSPLATLOC_CPU_TARGET": target, "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, __file__, "--one", str(seed), "--threads", str(threads), "--work", str(work),
           *(["--only", only] if only else [])]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"seed {seed} {target} {threads} threads failed:\n{done.stderr[-3000:]}")
    return {"seed": seed, "target": target, "threads": threads, "values": json.loads(done.stdout.splitlines()[-1])}


def main() -> None:
    from gsplatloc.compiled import cpu_targets

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--targets", nargs="+", default=None, help="CPU paths (default: every one this CPU runs)")
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--work", default=None, help="folder for the scene and the maps (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON lines, one per combination")
    ap.add_argument("--summary", action="store_true", help="only print and write the min / max of --out")
    ap.add_argument("--only", choices=("served_base", "other_intrinsics"), default=None,
                    help="measure only this part again on the maps already built, into their lines")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()

    work = Path(args.work or tempfile.mkdtemp(prefix="gsplatloc-margins-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.one:  # the child of run_combination: this process's target is set by the environment
        import torch

        torch.set_num_threads(args.threads[0])
        print(json.dumps(measure(args.seeds[0], work, args.only)), flush=True)
        return
    if not args.summary:
        old = {(x["seed"], x["target"], x["threads"]): x for x in
               (json.loads(y) for y in args.out.read_text().splitlines() if y.strip())} if args.out.is_file() else {}
        for seed in args.seeds:
            for target in args.targets or cpu_targets():
                for threads in args.threads:
                    line = run_combination(seed, target, threads, work, args.only)
                    if args.only:  # merged into the combination's full line
                        line = {**old[(seed, target, threads)], "values": {**old[(seed, target, threads)]["values"],
                                                                          **line["values"]}}
                    _record(args.out, line)
                    print(json.dumps(line), flush=True)
    lines = [json.loads(x) for x in args.out.read_text().splitlines() if x.strip()]
    table = summary(lines)
    combos = sorted({(x["seed"], x["target"], x["threads"]) for x in lines})
    _write_json(args.out.with_name(args.out.stem + "_summary.json"),
                json.dumps({"combinations": combos, "min_max": table}, indent=1) + "\n")
    print(f"{len(combos)} combinations: " + ", ".join(f"{s}/{t}/{n}" for s, t, n in combos))
    for k, (lo, hi) in table.items():
        print(f"{k:45s} {lo:10.4f} {hi:10.4f}")


if __name__ == "__main__":
    main()
