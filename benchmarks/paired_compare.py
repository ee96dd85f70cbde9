"""Two localizers (or two variants) compared query by query, with bootstrap intervals.

    .venv/bin/python benchmarks/paired_compare.py A B [--boot 10000] [--seed 0]

A and B are result files with per-query errors, each ``PATH`` or ``PATH:VARIANT``:

- a line of ``benchmarks/localize_ablation.py``'s output (``PATH:fine``, ``PATH:base``...;
  ``PATH@N:VARIANT`` takes its N-th line, default the first), or
- a localizer report with a ``queries`` list of ``name``, ``t_err_cm``, ``r_err_deg`` rows
  (the JSON of a structure-based baseline run), VARIANT ignored.

Only the queries both localized are paired (a query one of them lost is counted apart).
Prints one JSON object: per error (translation cm, rotation deg) both medians, the median
of the per-query differences B - A, the geometric mean of the per-query ratios B / A, how
many queries B has lower, and 95 % percentile-bootstrap intervals (queries resampled with
replacement, ``--boot`` times) of the difference of the two medians and of the geometric-
mean ratio. With a dozen queries these intervals are wide: a difference of medians whose
interval holds 0 is not a measured difference between A and B on that scene.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

#: ratios use errors floored here (cm / deg), so that a query one side solved exactly
#: does not make a ratio infinite
FLOOR = {"cm": 1e-3, "deg": 1e-3}


def load_errors(spec: str) -> tuple[str, dict[str, tuple[float, float]]]:
    """(label, {query name: (translation cm, rotation deg)}) of one result file; a query
    that was not localized has infinite errors."""
    path, _, variant = spec.partition(":")
    if not Path(path).is_file() and "@" in path:
        path, _, line_no = path.rpartition("@")
        index = int(line_no)
    else:
        index = 0
    if not Path(path).is_file():
        raise SystemExit(f"{spec}: no such file {path}")
    text = Path(path).read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if index >= len(lines):
            raise SystemExit(f"{spec}: {len(lines)} result lines, no line {index}")
        data = json.loads(lines[index])
    if "queries" in data:
        out = {}
        for q in data["queries"]:
            ok = q.get("success", True) and q.get("t_err_cm") is not None
            out[q["name"]] = (float(q["t_err_cm"]), float(q["r_err_deg"])) if ok else (math.inf, math.inf)
        return f"{Path(path).name}", out
    if "per_query" not in data:
        raise SystemExit(f"{spec}: neither a localize_ablation line (per_query) nor a report (queries)")
    variant = variant or "fine"
    rows = data["per_query"]
    if rows and variant not in rows[0]:
        raise SystemExit(f"{spec}: no variant {variant!r} (has {sorted(k for k in rows[0] if k != 'name')})")
    return f"{Path(path).name}:{variant}", {r["name"]: (float(r[variant]), float(r[variant + "_deg"])) for r in rows}


def compare(a: np.ndarray, b: np.ndarray, floor: float, boot: int, rng: np.random.Generator) -> dict:
    """Paired statistics of errors a, b [n] (finite)."""
    n = len(a)
    ratio = np.log(np.maximum(b, floor) / np.maximum(a, floor))
    idx = rng.integers(0, n, size=(boot, n))
    d_med = np.median(b[idx], axis=1) - np.median(a[idx], axis=1)
    g_mean = np.exp(ratio[idx].mean(axis=1))
    lo, hi = 2.5, 97.5
    return {"median_a": round(float(np.median(a)), 4), "median_b": round(float(np.median(b)), 4),
            "median_difference": round(float(np.median(b - a)), 4),
            "difference_of_medians_ci95": [round(float(np.percentile(d_med, lo)), 4),
                                           round(float(np.percentile(d_med, hi)), 4)],
            "geomean_ratio": round(float(np.exp(ratio.mean())), 3),
            "geomean_ratio_ci95": [round(float(np.percentile(g_mean, lo)), 3),
                                   round(float(np.percentile(g_mean, hi)), 3)],
            "b_lower": int((b < a).sum()), "paired": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="PATH[@LINE][:VARIANT] (the reference)")
    ap.add_argument("b", help="PATH[@LINE][:VARIANT] (compared against A)")
    ap.add_argument("--boot", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    ap.add_argument("--seed", type=int, default=0, help="bootstrap random seed")
    args = ap.parse_args()
    if args.boot < 100:
        raise SystemExit("--boot: at least 100 resamples")
    label_a, ea = load_errors(args.a)
    label_b, eb = load_errors(args.b)
    common = sorted(set(ea) & set(eb))
    if not common:
        raise SystemExit(f"{label_a} and {label_b} share no query names")
    both = [q for q in common if math.isfinite(ea[q][0]) and math.isfinite(eb[q][0])]
    if len(both) < 3:
        raise SystemExit(f"only {len(both)} queries localized by both: nothing to compare")
    rng = np.random.default_rng(args.seed)
    a = np.array([ea[q] for q in both])
    b = np.array([eb[q] for q in both])
    out = {"a": label_a, "b": label_b, "queries": len(common),
           "lost_by_a_only": sum(not math.isfinite(ea[q][0]) and math.isfinite(eb[q][0]) for q in common),
           "lost_by_b_only": sum(math.isfinite(ea[q][0]) and not math.isfinite(eb[q][0]) for q in common),
           "lost_by_both": sum(not math.isfinite(ea[q][0]) and not math.isfinite(eb[q][0]) for q in common),
           "translation_cm": compare(a[:, 0], b[:, 0], FLOOR["cm"], args.boot, rng),
           "rotation_deg": compare(a[:, 1], b[:, 1], FLOOR["deg"], args.boot, rng)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
