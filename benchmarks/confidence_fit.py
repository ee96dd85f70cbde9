"""The fit half of benchmarks/confidence.py: a weighted logistic regression on the pool,
single-signal baselines, ROC per map and pooled, calibration and the operating point."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

#: candidate models: name -> signals (gsplatloc.localize.confidence names)
MODELS = {
    "inliers": ("log_inliers",),
    "ncc": ("ncc",),
    "inliers+ncc": ("log_inliers", "ncc"),
    "inliers+coverage+ncc": ("log_inliers", "coverage", "ncc"),
    "match": ("log_inliers", "coverage", "ncc", "ncc_half"),
    "match+ratio": ("log_inliers", "inlier_ratio", "coverage", "ncc", "ncc_half"),
    "match+agreement+margin": ("log_inliers", "coverage", "ncc", "ncc_half", "agree_t", "agree_r", "margin"),
    "photometric": ("ncc", "ncc_half"),
}
#: L2 penalty on the coefficients (the positives and negatives separate: without it they diverge)
L2 = 0.0001
#: largest false-accept rate on the negatives at the operating point
MAX_FALSE_ACCEPT = 0.005


def _x(rec: dict, names: tuple) -> np.ndarray:
    s = rec["signals"]
    return np.array([np.log1p(s.get("inliers", 0.0)) if k == "log_inliers" else s.get(k, 0.0) for k in names])


def _weights(recs: list) -> np.ndarray:
    """Each map weighs the same (its records share weight 1)."""
    maps = [r["map"] for r in recs]
    n = {m: maps.count(m) for m in set(maps)}
    return np.array([1.0 / n[m] for m in maps])


def fit_logistic(X: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """Weighted, L2-penalised logistic regression: (coef [D], bias)."""
    def loss(p):
        z = X @ p[:-1] + p[-1]
        nll = np.sum(w * (np.logaddexp(0, z) - y * z)) / w.sum()
        g = w * (1 / (1 + np.exp(-z)) - y) / w.sum()
        return nll + L2 * np.sum(p[:-1] ** 2), np.concatenate([X.T @ g + 2 * L2 * p[:-1], [g.sum()]])

    res = minimize(loss, np.zeros(X.shape[1] + 1), jac=True, method="L-BFGS-B")
    return res.x[:-1], float(res.x[-1])


def scores(recs: list, names: tuple, coef, bias) -> np.ndarray:
    """Confidence per record (0 where nothing was solved)."""
    out = np.zeros(len(recs))
    for i, r in enumerate(recs):
        if r["solved"]:
            out[i] = 1 / (1 + np.exp(-(float(_x(r, names) @ coef) + bias)))
    return out


def roc(score: np.ndarray, y: np.ndarray) -> list:
    """[(threshold, false-accept rate, recall)] over the distinct scores."""
    pts = []
    for thr in np.unique(np.concatenate([score, [np.inf]])):
        acc = score >= thr
        pts.append((float(thr), float(acc[y == 0].mean()) if (y == 0).any() else 0.0,
                    float(acc[y == 1].mean()) if (y == 1).any() else 0.0))
    return pts


def ece(score: np.ndarray, y: np.ndarray, w: np.ndarray, bins: int = 10) -> tuple[float, list]:
    """Weighted expected calibration error over equal-width bins and the diagram's rows."""
    idx = np.minimum((score * bins).astype(int), bins - 1)
    total, rows = 0.0, []
    for b in range(bins):
        m = idx == b
        if m.any():
            conf, acc, wt = np.average(score[m], weights=w[m]), np.average(y[m], weights=w[m]), w[m].sum()
            total += wt * abs(conf - acc)
            rows.append({"bin": b, "confidence": float(conf), "accuracy": float(acc), "weight": float(wt / w.sum()),
                         "count": int(m.sum())})
    return float(total / w.sum()), rows


def operating_point(score: np.ndarray, y: np.ndarray, keep: np.ndarray, wrong_place: np.ndarray) -> dict:
    """The threshold: the lowest 0.05 step with at most MAX_FALSE_ACCEPT of the negatives
    and no wrong-place image accepted (``low``), unless that loses a ``keep`` record
    (localized and right today); ``high`` is the largest threshold keeping them all."""
    high = float(np.floor(score[keep].min() * 100) / 100) if keep.any() else 1.0
    low = 1.0
    for thr in np.arange(0.05, 1.0, 0.05):
        acc = score >= thr
        if acc[y == 0].mean() <= MAX_FALSE_ACCEPT and not acc[wrong_place].any():
            low = float(round(thr, 2))
            break
    thr = low if low <= high else high
    acc = score >= thr
    return {"threshold": thr, "low": low, "high": high, "false_accept": float(acc[y == 0].mean()),
            "recall": float(acc[y == 1].mean()), "false_accepts": int(acc[y == 0].sum()),
            "negatives": int((y == 0).sum()), "kept_lost": int((keep & ~acc).sum())}


def _single_signal(recs, y, keep, name):
    """The best threshold of one raw signal: the largest that keeps every ``keep`` record."""
    v = np.array([(_x(r, (name,))[0] if r["solved"] else -np.inf) for r in recs])
    thr = v[keep].min()
    acc = v >= thr
    return {"threshold": float(thr), "false_accept": float(acc[y == 0].mean()), "false_accepts": int(acc[y == 0].sum())}


def _plot(out_dir: Path, per_map_roc: dict, diagram: list) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4.2))
    for name, pts in per_map_roc.items():
        fa, rc = zip(*sorted((100 * p[1], p[2]) for p in pts))
        ax[0].step(fa, rc, where="post", label=name, lw=2.5 if name == "pooled" else 1.2)
    ax[0].set(xlabel="false accepts (% of the negatives)", ylabel="recall (right positives)", xlim=(-0.2, 5),
              ylim=(0.5, 1.02), title="ROC of the confidence, per map and pooled")
    ax[0].legend(fontsize=8)
    ax[1].plot([0, 1], [0, 1], "k:", lw=1)
    ax[1].plot([r["confidence"] for r in diagram], [r["accuracy"] for r in diagram], "o-")
    for r in diagram:
        ax[1].annotate(str(r["count"]), (r["confidence"], r["accuracy"]), fontsize=7)
    ax[1].set(xlabel="confidence", ylabel="fraction right", title="reliability (pooled, maps weighted equally)")
    fig.tight_layout()
    path = out_dir / "confidence_reliability.png"
    fig.savefig(path, dpi=110)
    return path


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def fit(args) -> None:
    pool = json.loads(Path(args.pool).read_text())
    recs = pool["records"]
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    y = np.array([r["label"] for r in recs], float)
    w = _weights(recs)
    keep = np.array([bool(r.get("today_right")) for r in recs])
    place = np.array([r["kind"] == "other_place" for r in recs])
    solved = np.array([r["solved"] for r in recs])
    models = {}
    for name, names in MODELS.items():
        X = np.stack([_x(r, names) for r in recs])[solved]
        coef, bias = fit_logistic(X, y[solved], w[solved])
        sc = scores(recs, names, coef, bias)
        e, diagram = ece(sc, y, w)
        models[name] = {"signals": list(names), "coef": coef.tolist(), "bias": bias, "ece": e,
                        "operating_point": operating_point(sc, y, keep, place), "diagram": diagram,
                        "per_map": {}, "leave_one_map_out": {}}
        for m in sorted(set(r["map"] for r in recs)):
            sel = np.array([r["map"] == m for r in recs])
            op = models[name]["operating_point"]["threshold"]
            models[name]["per_map"][m] = {"false_accepts": int((sc[sel & (y == 0)] >= op).sum()),
                                          "negatives": int((sel & (y == 0)).sum()),
                                          "recall": float((sc[sel & (y == 1)] >= op).mean()),
                                          "roc": roc(sc[sel], y[sel])}
            tr = ~sel & solved
            c2, b2 = fit_logistic(np.stack([_x(r, names) for r in recs])[tr], y[tr], w[tr])
            s2 = scores(recs, names, c2, b2)
            thr2 = operating_point(s2[~sel], y[~sel], keep[~sel], place[~sel])["threshold"]
            models[name]["leave_one_map_out"][m] = {
                "threshold": thr2, "false_accepts": int((s2[sel & (y == 0)] >= thr2).sum()),
                "kept_lost": int((sel & keep & (s2 < thr2)).sum())}
    baselines = {k: _single_signal(recs, y, keep, k) for k in ("log_inliers", "ncc", "ncc_half", "coverage")}
    chosen = models[args.model]
    per_map_roc = {m: v["roc"] for m, v in chosen["per_map"].items()}
    per_map_roc["pooled"] = roc(scores(recs, tuple(chosen["signals"]), np.array(chosen["coef"]), chosen["bias"]), y)
    png = _plot(out_dir, per_map_roc, chosen["diagram"])
    cost = [r["confidence_s"] for r in recs if r.get("confidence_s")]
    summary = {"pool": str(args.pool), "records": len(recs), "chosen": args.model,
               "make_up": _make_up(recs), "baselines_at_keep_all": baselines,
               "confidence_cost_s": {"median": float(np.median(cost)), "p90": float(np.percentile(cost, 90)),
                                     "max": float(np.max(cost))},
               "models": {k: {kk: vv for kk, vv in v.items() if kk != "per_map"} | {
                   "per_map": {m: {kk: vv for kk, vv in pm.items() if kk != "roc"} for m, pm in v["per_map"].items()}}
                   for k, v in models.items()},
               "roc": per_map_roc, "figure": str(png)}
    _write_json(out_dir / "confidence_fit.json", summary)
    _write_json(out_dir / "confidence_pool.json", {"records": [
        {k: r[k] for k in ("map", "image_scene", "kind", "variant", "label", "solved", "signals")}
        | {"today_right": bool(r.get("today_right"))} for r in recs]})
    _print(summary, models)


def _make_up(recs: list) -> dict:
    out: dict = {}
    for r in recs:
        key = f"{r['map']}/{r['kind']}/{'pos' if r['label'] else 'neg'}"
        out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items()))


def _print(summary: dict, models: dict) -> None:
    print(json.dumps(summary["make_up"], indent=0))
    print("baselines (threshold keeping every query right today):")
    for k, v in summary["baselines_at_keep_all"].items():
        print(f"  {k:12s} thr {v['threshold']:.3f}  false accepts {v['false_accepts']} ({v['false_accept']:.4f})")
    for k, v in models.items():
        op = v["operating_point"]
        pm = " ".join(f"{m}:{d['false_accepts']}/{d['negatives']}" for m, d in v["per_map"].items())
        lomo = " ".join(f"{m}:{d['false_accepts']}FA/{d['kept_lost']}lost"
                        for m, d in v["leave_one_map_out"].items())
        print(f"{k:24s} thr {op['threshold']:.2f} [{op['low']:.2f}, {op['high']:.2f}] lost {op['kept_lost']} FA {op['false_accepts']}/{op['negatives']} ECE {v['ece']:.3f} "
              f"per map {pm} | leave-one-map-out FA {lomo}")
        print("   coef", dict(zip(v["signals"], np.round(v["coef"], 4))), "bias", round(v["bias"], 4))
    print("confidence cost per query (s):", summary["confidence_cost_s"])
