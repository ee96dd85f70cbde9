"""Figures of a localization run (matplotlib, PNG): error CDFs, the warp refinement at
work, accuracy vs. refinement iteration, and a top-down view of map and cameras."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..geometry import camera_center
from ..util import atomic_path
from .metrics import pose_error

COLORS = {"coarse": "#d62728", "base": "#1f77b4", "fine": "#2ca02c", "adam": "#9467bd"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def error_cdf(report: dict, path: Path) -> Path:
    """Cumulative distribution of translation (cm) and rotation (deg) errors per variant."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for v, block in report["variants"].items():
        for ax, key in zip(axes, ("translation_cm", "rotation_deg")):
            e = np.sort([q[key] for q in block["per_query"]])
            n = len(e)
            if n == 0:
                continue
            finite = e[np.isfinite(e)]
            y = np.arange(1, len(finite) + 1) / n * 100
            ax.step(np.maximum(finite, 1e-3), y, where="post", color=COLORS.get(v), label=f"{v} ({len(finite)}/{n})")
    for ax, label in zip(axes, ("translation error [cm]", "rotation error [deg]")):
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("queries [%]")
        ax.set_ylim(0, 100)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right")
    fig.suptitle(f"{report['scene']}: error CDF")
    return _save(fig, path)


def accuracy_vs_iteration(curves: dict, path: Path, scene: str = "") -> Path:
    """``curves``: {label: (iterations [I], pct_1cm1deg [I], pct_5cm5deg [I])}."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for label, (it, p1, p5) in curves.items():
        c = COLORS.get(label.split()[0], None)
        ax.plot(it, p5, "-", color=c, label=f"{label}: < 5 cm / 5 deg")
        ax.plot(it, p1, "--", color=c, label=f"{label}: < 1 cm / 1 deg")
    ax.set_xlabel("warp refinement iteration")
    ax.set_ylabel("queries [%]")
    ax.set_ylim(0, 102)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{scene}: accuracy during warp refinement")
    return _save(fig, path)


def curves_from_histories(frames, start_poses, histories: Sequence[list], units_to_cm: float = 100.0):
    """Fraction of queries under 1cm/1deg and 5cm/5deg after each refinement iteration.

    ``start_poses[i]`` is query i's pose before refinement (None = not localized) and
    ``histories[i]`` its pose after each iteration (shorter histories hold their last pose).
    """
    n_it = max([len(h) for h in histories] + [0])
    p1, p5 = [], []
    for it in range(n_it + 1):
        ok1 = ok5 = 0
        for f, s, h in zip(frames, start_poses, histories):
            if s is None:
                continue
            R, t = s if it == 0 or not h else h[min(it, len(h)) - 1]
            dt, dr = pose_error(R, t, f.R, f.t)
            dt *= units_to_cm
            ok1 += dt < 1 and dr < 1
            ok5 += dt < 5 and dr < 5
        p1.append(100 * ok1 / max(len(frames), 1))
        p5.append(100 * ok5 / max(len(frames), 1))
    return np.arange(n_it + 1), np.array(p1), np.array(p5)


def warp_at_work(query: np.ndarray, renders: Sequence[tuple[str, np.ndarray]], path: Path, title: str = "") -> Path:
    """Query blended with the render at successive poses (top), absolute error (bottom).

    ``query`` RGB uint8/float [H,W,3]; ``renders``: [(label, rgb [H,W,3] in [0,1])]."""
    plt = _plt()
    q = query.astype(np.float32) / (255.0 if query.dtype == np.uint8 else 1.0)
    if not renders:  # nothing localized: the query alone, said so
        renders = [("not localized: no pose to render", np.zeros_like(q))]
    n = len(renders)
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 5.2), squeeze=False)
    for i, (label, r) in enumerate(renders):
        r = np.clip(r, 0, 1)
        axes[0, i].imshow(0.5 * q + 0.5 * r)
        axes[0, i].set_title(label, fontsize=9)
        err = np.abs(q - r).mean(-1)
        axes[1, i].imshow(err, cmap="inferno", vmin=0, vmax=0.5)
        axes[1, i].set_title(f"|query - render|  mean {err.mean():.3f}", fontsize=8)
        for a in axes[:, i]:
            a.set_axis_off()
    fig.suptitle(title)
    return _save(fig, path)


def top_down(means: np.ndarray, colors: np.ndarray, frames, results: dict, path: Path, title: str = "",
             mapping_frames=None, max_points: int = 30000) -> Path:
    """Gaussians seen from above with ground-truth and estimated query cameras.

    "Up" is the mean of the cameras' image-up directions (-y axis), so it works for any
    scene frame. ``results``: {variant: [LocalizationResult]} aligned with ``frames``.
    """
    plt = _plt()
    allf = list(frames) + list(mapping_frames or [])
    up = -np.mean([f.R[1] for f in allf], axis=0)
    up /= np.linalg.norm(up) + 1e-12
    a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    P = np.stack([a, b])  # world -> plane
    rng = np.random.default_rng(0)
    sel = rng.choice(len(means), min(max_points, len(means)), replace=False) if len(means) else []
    fig, ax = plt.subplots(figsize=(7, 7))
    if len(sel):
        xy = means[sel] @ P.T
        # keep the Gaussians within the cameras' height band so walls and ceilings don't cover the view
        h = means[sel] @ up
        hc = np.array([f.center @ up for f in allf])
        keep = (h < hc.max() + 0.5 * np.ptp(xy[:, 0])) if len(hc) else slice(None)
        ax.scatter(xy[keep, 0], xy[keep, 1], s=0.3, c=np.clip(colors[sel][keep], 0, 1), alpha=0.6, rasterized=True)
    if mapping_frames:
        mc = np.array([f.center for f in mapping_frames]) @ P.T
        ax.plot(mc[:, 0], mc[:, 1], ".", color="0.5", ms=3, label="mapping cameras")
    gt = np.array([f.center for f in frames]) @ P.T
    span = max(np.ptp(gt, axis=0).max(), 1e-3)
    arrow = 0.06 * span if len(gt) > 1 else 0.1

    def draw(C, R, color, label, marker):
        xy = C @ P.T
        d = R[2] @ P.T
        d = d / (np.linalg.norm(d) + 1e-12) * arrow
        ax.plot(xy[0], xy[1], marker, color=color, ms=6, label=label, mfc="none" if marker == "o" else color)
        ax.plot([xy[0], xy[0] + d[0]], [xy[1], xy[1] + d[1]], "-", color=color, lw=1)

    for i, f in enumerate(frames):
        draw(f.center, f.R, "k", "ground truth" if i == 0 else None, "o")
    for v, res in results.items():
        first = True
        for r in res:
            if r.localized:
                draw(camera_center(r.R, r.t), r.R, COLORS.get(v, "C0"), v if first else None, "x")
                first = False
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "top-down view")
    ax.grid(True, alpha=0.2)
    return _save(fig, path)
