"""Estimates for the viewer: poses files, their ``.unlocalized.txt`` lists and reports
(docs/formats.md#poses-files, docs/report.md); the error colour scale. Plain numpy."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..errors import GsplatlocError
from ..geometry import check_rotation, quat_to_rotmat


def read_poses_file(path: Union[str, Path]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``name qw qx qy qz tx ty tz`` lines (world-to-camera) -> {name: (R, t)}."""
    path = Path(path)
    if not path.is_file():
        raise GsplatlocError(f"{path}: poses file not found")
    poses = {}
    for no, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            if len(parts) != 8:
                raise ValueError(f"expected 8 fields, got {len(parts)}")
            q = np.array([float(v) for v in parts[1:5]])
            t = np.array([float(v) for v in parts[5:8]])
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
                raise ValueError("non-finite value")
            if abs(np.linalg.norm(q) - 1) > 0.01:
                raise ValueError(f"quaternion norm {np.linalg.norm(q):.4f} is not 1")
        except ValueError as e:
            raise GsplatlocError(f"{path}:{no}: bad pose line ({e}); expected name qw qx qy qz tx ty tz") from None
        poses[parts[0]] = (check_rotation(quat_to_rotmat(q), f"{path}:{no}"), t)
    return poses


def unlocalized_path(poses_path: Union[str, Path]) -> Path:
    """``POSES.unlocalized.txt`` beside ``POSES.txt`` (as ``gsplatloc localize`` writes it)."""
    p = Path(poses_path)
    return p.with_name(p.stem + ".unlocalized.txt")


def read_unlocalized(path: Union[str, Path]) -> dict[str, str]:
    """``name reason`` lines (``#`` comments skipped) -> {name: reason}; {} if no file."""
    path = Path(path)
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        name, _, reason = line.strip().partition(" ")
        out[name] = reason.strip()
    return out


def read_report(report: Union[str, Path, dict]) -> dict[str, dict[str, dict]]:
    """A report (file or dict, docs/report.md) -> {variant: {query name: per_query entry}}."""
    if not isinstance(report, dict):
        path = Path(report)
        if not path.is_file():
            raise GsplatlocError(f"{path}: report not found")
        try:
            report = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise GsplatlocError(f"{path}: not a report JSON ({e})") from None
    variants = report.get("variants") if isinstance(report, dict) else None
    if not isinstance(variants, dict):
        raise GsplatlocError("report: no 'variants' block (expected the JSON of `gsplatloc evaluate --out`)")
    return {v: {q["name"]: q for q in block.get("per_query", []) if "name" in q} for v, block in variants.items()}


def split_poses_arg(text: str) -> tuple[Optional[str], Path]:
    """``VARIANT=POSES.txt`` -> (variant, path); a plain path -> (None, path)."""
    head, sep, tail = str(text).partition("=")
    if sep and head and "/" not in head and not Path(text).exists():
        return head, Path(tail)
    return None, Path(text)


def error_color(translation_cm: float, rotation_deg: float) -> tuple[int, int, int]:
    """Green (<= 1 cm and 1 deg) through yellow to red (>= 10 cm or 5 deg): the recall
    thresholds of docs/conventions.md; grey when the error is unknown (no ground truth)."""
    if translation_cm is None or rotation_deg is None or (math.isnan(translation_cm) or math.isnan(rotation_deg)):
        return (128, 128, 128)
    # 0 at 1 cm / 1 deg, 1 at 10 cm / 5 deg, log-spaced in between
    st = math.log10(max(translation_cm, 1.0)) if math.isfinite(translation_cm) else 1.0
    sr = math.log(max(rotation_deg, 1.0)) / math.log(5.0) if math.isfinite(rotation_deg) else 1.0
    s = min(1.0, max(st, sr, 0.0))
    if s < 0.5:
        return (int(round(510 * s)), 200, 0)
    return (255, int(round(200 * (2 - 2 * s))), 0)
