"""The localizer: Coarse (XFeat -> landmarks or Gaussians -> PnP), Fine (render and
match -> PnP) and Base (photometric warp refinement), as in GSplatLoc
(docs/architecture.md).

    loc = Localizer(GaussianMap.load("MAP"), device="cpu")
    res = loc.localize(image_rgb_uint8, K, variant="base")
    if res.localized: R, t = res.R, res.t   # world-to-camera

Variants: ``coarse`` = step 1; ``base`` = 1 + warp; ``fine`` = 1 + Fine + warp.
A ``prior`` pose skips the coarse stage (tracking, or refining another method's pose).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch

from ..errors import GsplatlocError
from ..features import get_extractor, image_to_tensor
from ..features.xfeat import Keypoints
from ..geometry import resize_intrinsics, rot90_camera
from ..mapping.gaussians import GaussianMap
from ..util import resolve_device
from ..util.constants import REFERENCE_SIDE_PX
from .coarse import CoarseStage
from .confidence import Matches, confidence, low_confidence_reason, pose_signals
from .config import LocalizerConfig
from .fine import FINE_TOP_K, FineStage
from .pnp import pixel_scale
from .refine import MIN_QUERY_SIDE, WarpStage
from .result import LocalizationResult, StageTimer
from .verify import Verification, scaled_size

VARIANTS = ("coarse", "base", "fine")

#: quarter turns (counter-clockwise) of the query tried by the roll search
ROLL_QUARTER_TURNS = (1, 2, 3)


@dataclass
class _Query:
    """A prepared query: RGB uint8 [H,W,3], K [3,3], the image as a float tensor
    [3,H,W], its keypoints, and the quarter turns ``roll`` applied to the image as given
    (camera rotation ``Rr``: poses of the turned image map back by Rr^T)."""

    image: np.ndarray
    K: np.ndarray
    tensor: torch.Tensor
    roll: int = 0
    Rr: np.ndarray = field(default_factory=lambda: np.eye(3))
    kp: object = None
    kp_fine: object = None
    fine: bool = False  # Fine will run: extract its keypoints too

    def unroll(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A pose of the turned image as a pose of the image as given (copies)."""
        if not self.roll:
            return np.array(R, dtype=np.float64), np.array(t, dtype=np.float64)
        return self.Rr.T @ R, self.Rr.T @ t


class Localizer(CoarseStage, FineStage, WarpStage, Verification):
    """Localize RGB images against a :class:`GaussianMap` on ``device`` (cpu or cuda)."""

    def __init__(self, gmap: Union[GaussianMap, str, Path], device: str = "auto",
                 config: Optional[LocalizerConfig] = None):
        self.device = torch.device(resolve_device(device))
        if not isinstance(gmap, GaussianMap):
            gmap = GaussianMap.load(gmap)
        self.map = gmap.to(self.device)
        self.config = config or LocalizerConfig()
        if self.config.max_side is None:
            self.config = dataclasses.replace(self.config, max_side=int(gmap.meta.get("feature_resolution", REFERENCE_SIDE_PX)))
        if self.config.warp_max_side is None:
            side = gmap.render_side or self.config.max_side
            self.config = dataclasses.replace(self.config, warp_max_side=int(side))
        self.extractor = get_extractor(self.device)
        ext = gmap.meta.get("training", {}).get("extent")
        self.extent = float(ext) if ext else float((self.map.means - self.map.means.mean(0)).norm(dim=1).median())
        self._set_coarse_targets()

    # ------------------------------------------------------------------ helpers
    def _render(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int, features: bool):
        """The map's render (RenderOutput) at world-to-camera (R [3,3], t [3]) with K [3,3]."""
        vm = torch.eye(4, device=self.device)
        vm[:3, :3] = torch.tensor(np.asarray(R), dtype=torch.float32)
        vm[:3, 3] = torch.tensor(np.asarray(t), dtype=torch.float32)
        with torch.no_grad():
            return self.map.render(vm, torch.as_tensor(K, dtype=torch.float32, device=self.device), width, height,
                                   features=features, backend=self.config.backend)

    @staticmethod
    def _prepare(image: np.ndarray, K: np.ndarray, max_side: Optional[int]) -> tuple[np.ndarray, np.ndarray, float]:
        """Check the query (RGB [H,W,3]) and K [3,3] and resize both (area) to ``max_side``
        when larger: (image, K, scale)."""
        import cv2

        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
            raise GsplatlocError("query image must be an RGB array [H,W,3]")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise GsplatlocError(f"invalid intrinsics K={K.tolist()}")
        H, W = image.shape[:2]
        if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
            raise GsplatlocError(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the {W}x{H} image "
                                 "(intrinsics for another image size?)")
        s = 1.0
        if max_side and max(H, W) > max_side:
            s = max_side / max(H, W)
            w2, h2 = scaled_size(W, H, s, MIN_QUERY_SIDE)
            image = cv2.resize(image, (w2, h2), interpolation=cv2.INTER_AREA)
            K = resize_intrinsics(K, W, H, w2, h2)
        return image, K, s

    def _fail(self, name: str, reason: str, timer: StageTimer, t_start: float, diag: dict, n_inl: int = 0):
        timer.add("total", t_start)
        diag["reason"] = reason
        return LocalizationResult(name, False, None, None, n_inl, timer.t, diag, reason)

    # ------------------------------------------------------------------ entry points
    def localize(self, image: np.ndarray, K: np.ndarray, variant: str = "base",
                 prior: Optional[tuple[np.ndarray, np.ndarray]] = None, name: str = "query",
                 record: bool = False) -> LocalizationResult:
        """Localize an RGB uint8 image [H,W,3] with intrinsics K [3,3] (COLMAP convention).

        Returns a :class:`LocalizationResult`; ``localized=False`` (with ``reason``) when
        the query has too few features or PnP inliers, or its pose's confidence is below
        ``min_confidence`` -- never a made-up pose.
        """
        return self.localize_variants(image, K, (variant,), prior, name, record)[variant]

    def localize_variants(self, image: np.ndarray, K: np.ndarray, variants=VARIANTS,
                          prior: Optional[tuple[np.ndarray, np.ndarray]] = None, name: str = "query",
                          record: bool = False) -> dict[str, LocalizationResult]:
        """Several variants of one query sharing the keypoints and the coarse stage.

        Each result's timing counts the shared stages as if the variant ran alone. When
        the upright query fails Coarse (or its verification) and ``roll_search`` is on,
        the query turned by 90, 180 and 270 degrees is tried (a phone held sideways);
        the verified best wins, and every pose returned is for the image as given.
        """
        for v in variants:
            if v not in VARIANTS:
                raise GsplatlocError(f"unknown variant {v!r} (coarse, base or fine)")
        timer = StageTimer(self.device)
        t_start = time.perf_counter()
        diag: dict = {}
        image, K, _ = self._prepare(image, K, self.config.max_side)
        q = _Query(image, K, image_to_tensor(image, self.device), fine="fine" in variants)
        if prior is None or "fine" in variants:
            self._keypoints(q, timer, diag)
        if prior is None:
            found = self._coarse_stage(q, timer, diag)
            if isinstance(found, str) and self.config.roll_search and self.config.verify_ncc is not None:
                rolled = self._roll_search(q, timer, diag)
                if rolled is not None:
                    q, found = rolled
            if isinstance(found, str):
                fail = self._fail(name, found, timer, t_start, diag, diag.get("num_inliers", 0))
                return {v: dataclasses.replace(fail, timing=dict(fail.timing)) for v in variants}
            R0, t0_, n_inl = found
        else:
            R0 = np.asarray(prior[0], dtype=np.float64)
            t0_ = np.asarray(prior[1], dtype=np.float64)
            n_inl = 0
        diag["coarse_pose"] = q.unroll(R0, t0_)
        shared, shared_elapsed = dict(timer.t), time.perf_counter() - t_start
        return {v: self._variant(v, q, R0, t0_, n_inl, shared, shared_elapsed, dict(diag), name, record)
                for v in variants}

    def _keypoints(self, q: _Query, timer: StageTimer, diag: dict) -> None:
        """The query's keypoints: ``top_k`` for Coarse (``q.kp``) and, with ``q.fine``, the
        :data:`FINE_TOP_K` strongest for Fine (``q.kp_fine``; XFeat ranks by score, so
        Coarse's are its first ``top_k``): one extraction."""
        t0 = time.perf_counter()
        top_k = self.config.top_k
        n = max(top_k, FINE_TOP_K) if q.fine and self.fine_matching == "landmarks" else top_k
        kp = self.extractor.keypoints(q.tensor, n)
        q.kp_fine = kp
        q.kp = kp if len(kp) <= top_k else Keypoints(kp.keypoints[:top_k], kp.scores[:top_k], kp.descriptors[:top_k])
        timer.add("features", t0)
        diag["num_keypoints"] = len(q.kp)

    def _coarse_stage(self, q: _Query, timer: StageTimer, diag: dict):
        """Coarse + verification of the query as it is: (R, t, inliers), or the reason
        (a string) it failed."""
        if len(q.kp) < self.config.pnp.min_inliers:
            return f"too few keypoints ({len(q.kp)})"
        H, W = q.image.shape[:2]
        res, ncc = self.coarse(q.kp, q.K, W, H, timer, diag, image=q.image)
        if not res.success:
            return res.reason
        thr = self.config.verify_ncc
        if thr is not None:
            diag["verify_ncc"] = ncc
            if ncc < thr:
                return f"pose failed photometric verification (NCC {ncc:.2f} < {thr})"
        return res.R, res.t, res.num_inliers

    def _roll_search(self, q: _Query, timer: StageTimer, diag: dict):
        """Coarse on the query turned by 1, 2 and 3 quarter turns; the verified best as
        (turned query, (R, t, inliers) in its frame), or None. ``diag`` gets the winner's
        diagnostics and ``roll_tried`` = [(turns, NCC or reason)]."""
        best, tried = None, []
        for k in ROLL_QUARTER_TURNS:
            img = np.ascontiguousarray(np.rot90(q.image, k))
            Kr, Rr, _, _ = rot90_camera(q.K, q.image.shape[1], q.image.shape[0], k)
            qr = _Query(img, Kr, image_to_tensor(img, self.device), roll=k, Rr=Rr, fine=q.fine)
            d: dict = {}
            self._keypoints(qr, timer, d)
            found = self._coarse_stage(qr, timer, d)
            tried.append((k, found if isinstance(found, str) else round(d["verify_ncc"], 4)))
            if not isinstance(found, str) and (best is None or d["verify_ncc"] > best[2]["verify_ncc"]):
                best = (qr, found, d)
        diag["roll_tried"] = tried
        if best is None:
            return None
        diag.update(best[2])
        diag["roll_quarter_turns"] = best[0].roll
        return best[0], best[1]

    def _variant(self, v: str, q: _Query, R, t, n, shared: dict, shared_elapsed: float, d: dict, name: str,
                 record: bool) -> LocalizationResult:
        """One variant from the shared coarse pose (R, t) in the (possibly turned) query's frame."""
        tv = StageTimer(self.device)
        tv.t = dict(shared)
        t_v = time.perf_counter()
        H, W = q.image.shape[:2]
        start = (R, t)
        if v == "fine" and q.kp is not None and len(q.kp) >= self.config.pnp.min_inliers:
            R, t, n = self.fine(q.kp_fine, R, t, q.K, W, H, tv, d, image=q.image)
            d["fine_pose"] = q.unroll(R, t)
        warp = self.config.fine_warp if d.get("fine_matching") == "landmarks" else "on"
        query = q.tensor.permute(1, 2, 0)
        matched = d.get("fine_matches") is not None  # (when Fine found no pose, the warp is its only refinement)
        if v == "base" or (v == "fine" and warp != "off"):
            gate = v == "fine" and warp == "auto" and matched
            R, t = self._gated_warp(gate, query, R, t, q.K, W, H, tv, d, record)
        if v == "fine" and self.config.fine_mean_with_base and matched:
            base, (R, t) = self._fine_mean(query, (R, t), start, q.K, W, H, tv, d)
            d["fine_base_pose"] = q.unroll(*base)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            tv.t["total"] = shared_elapsed + (time.perf_counter() - t_v)
            return LocalizationResult(name, False, None, None, n, tv.t, d, "non-finite pose")
        conf = self._score(q, R, t, d, tv)
        tv.t["total"] = shared_elapsed + (time.perf_counter() - t_v)
        thr = self.config.min_confidence
        if conf < thr:
            d["reason"] = low_confidence_reason(conf, thr)
            return LocalizationResult(name, False, None, None, n, tv.t, d, d["reason"], conf)
        R, t = q.unroll(R, t)
        return LocalizationResult(name, True, R, t, n, tv.t, d, confidence=conf)

    def _score(self, q: _Query, R: np.ndarray, t: np.ndarray, d: dict, timer: StageTimer) -> float:
        """Confidence of the pose (R, t) in the (possibly turned) query's frame; its signals
        go to ``d["confidence_signals"]``."""
        t0 = time.perf_counter()
        sig = pose_signals(self, q.image, q.K, R, t, timer, d.get("matches"))
        d["confidence_signals"] = sig
        conf = confidence(sig)
        d["confidence_s"] = time.perf_counter() - t0
        return conf

    def score_pose(self, image: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                   matches: Optional[Matches] = None) -> tuple[float, dict]:
        """(confidence, signals) of a pose (R [3,3], t [3] world-to-camera) for an RGB uint8
        query [H,W,3] with K [3,3], scored as if the localizer had returned it: against
        ``matches`` (a result's ``diagnostics["matches"]``) or the query's own Coarse matches."""
        image, K, _ = self._prepare(image, K, self.config.max_side)
        timer = StageTimer(self.device)
        if matches is None:
            kp = self.extractor.keypoints(image_to_tensor(image, self.device), self.config.top_k)
            p2, p3 = self.correspondences(kp)
            H, W = image.shape[:2]
            matches = Matches(p2, p3, self._coarse_pnp.max_reproj_error * pixel_scale(W, H))
        sig = pose_signals(self, image, K, np.asarray(R, np.float64), np.asarray(t, np.float64), timer, matches)
        return confidence(sig), sig
