"""Localize a scene's query frames and compare with their ground truth.

``evaluate(localizer, scene, variants)`` returns the report of docs/report.md;
``format_table(report)`` prints it the way the paper's tables read.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

from tqdm.auto import tqdm

from ..errors import GsplatlocError
from ..localize import VARIANTS, LocalizationResult, Localizer
from ..localize.result import STAGES
from ..util import write_json  # noqa: F401  (re-exported: the report writer)
from .metrics import RECALL_THRESHOLDS, median, pose_error, summarize


def run_queries(localizer: Localizer, frames, variants: Sequence[str], progress: bool = True,
                record: bool = False) -> dict[str, list[LocalizationResult]]:
    """Localize every frame (a Scene's query frames) with every variant.

    A query whose image is missing or unreadable becomes a failed result with its reason;
    the run continues.
    """
    results: dict[str, list[LocalizationResult]] = {v: [] for v in variants}
    for f in tqdm(frames, desc="localizing", disable=not progress, dynamic_ncols=True):
        out = frame_results(localizer, f, variants, record)
        first = out[variants[0]]
        if progress and first.diagnostics.get("load_error"):
            tqdm.write(f"{f.name}: failed ({first.reason})")
        for v in variants:
            results[v].append(out[v])
    return results


def frame_results(localizer: Localizer, frame, variants: Sequence[str], record: bool = False
                  ) -> dict[str, LocalizationResult]:
    """{variant: result} of one query frame; an unreadable image is a failed result per variant."""
    try:
        img = frame.load_image()
        return localizer.localize_variants(img, frame.camera.K, variants, name=frame.name, record=record)
    except GsplatlocError as e:
        return {v: LocalizationResult(frame.name, False, None, None, 0, {k: 0.0 for k in STAGES},
                                      {"reason": str(e), "load_error": True}, str(e)) for v in variants}


def variant_report(frames, results: list[LocalizationResult], units_to_cm: float = 100.0) -> dict:
    """The per-variant block of the report contract."""
    per_query = []
    tr, rot = [], []
    for f, r in zip(frames, results):
        dt, dr = pose_error(r.R, r.t, f.R, f.t) if r.localized else (math.inf, math.inf)
        tcm = dt * units_to_cm
        tr.append(tcm)
        rot.append(dr)
        per_query.append({"name": r.name, "translation_cm": tcm, "rotation_deg": dr, "localized": bool(r.localized),
                          "num_inliers": int(r.num_inliers), "confidence": float(r.confidence), "time_s": float(r.timing.get("total", 0.0)),
                          **({"reason": r.reason} if r.reason else {})})
    s = summarize(tr, rot)
    timing = {k: median([r.timing.get(k, 0.0) for r in results]) if results else math.nan for k in STAGES}
    return {
        "num_queries": len(results),
        "num_localized": int(sum(r.localized for r in results)),
        "median_translation_cm": s["median_translation_cm"],
        "median_rotation_deg": s["median_rotation_deg"],
        "recall": s["recall"],
        "timing_s": timing,
        "per_query": per_query,
    }


def evaluate(localizer: Localizer, scene, variants: Iterable[str] = VARIANTS, map_path: str = "",
             progress: bool = True, record: bool = False, return_results: bool = False):
    """Report dict (docs/report.md) for ``scene``'s query frames."""
    variants = tuple(variants)
    if not scene.queries:
        raise GsplatlocError(f"{scene.root}: the scene has no query frames (test.txt) to evaluate")
    results = run_queries(localizer, scene.queries, variants, progress, record)
    report = build_report(scene, results, map_path, str(localizer.device))
    return (report, results) if return_results else report


def build_report(scene, results: dict[str, list[LocalizationResult]], map_path: str, device: str) -> dict:
    """The report dict of ``results`` ({variant: a result per query frame, in order})."""
    return {
        "scene": scene.name,
        "map": str(map_path),
        "device": device,
        "variants": {v: variant_report(scene.queries, rs) for v, rs in results.items()},
    }


def format_table(report: dict) -> str:
    """A fixed-width table: per variant, medians, recalls and median seconds per stage."""
    rec = [name for name, _, _ in RECALL_THRESHOLDS]
    head = (f"{'variant':8s} {'loc':>7s} {'median cm':>10s} {'deg':>7s} "
            + " ".join(f"{n:>10s}" for n in rec) + " " + " ".join(f"{s[:7]:>7s}" for s in STAGES))
    lines = [f"scene {report['scene']}  (device {report['device']}; times are median seconds per query)", head]
    for v, b in report["variants"].items():
        t = b["timing_s"]
        lines.append(
            f"{v:8s} {b['num_localized']:>3d}/{b['num_queries']:<3d} {b['median_translation_cm']:>10.2f} "
            f"{b['median_rotation_deg']:>7.3f} " + " ".join(f"{100 * b['recall'][n]:>9.1f}%" for n in rec) + " "
            + " ".join(f"{t[s]:>7.3f}" for s in STAGES))
    return "\n".join(lines)


