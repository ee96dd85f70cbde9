"""Coarse: the query's XFeat keypoints matched to the map's landmarks (or its Gaussians'
features), then PnP-RANSAC; with verification, several pose hypotheses are scored
photometrically and the best kept."""
from __future__ import annotations

import dataclasses
import time
from typing import Optional

import numpy as np

from ..errors import GsplatlocError
from .confidence import Matches
from .matching import match_descriptors, normalize_features
from .pnp import PnPConfig, PnPResult, pixel_scale, reprojection_sigma, solve_pnp
from .result import StageTimer

#: pose hypotheses tried at most when the best one's inlier ratio is low ...
COARSE_HYPOTHESES = 3
#: ... below this fraction of the matches
HYPOTHESES_BELOW_RATIO = 0.3
#: PnP inlier threshold (px at 640, scaled like pnp.max_reproj_error) against landmarks,
#: which are precise enough for a tight one
LANDMARK_REPROJ_ERROR = 4.0
#: ... widened to this many times the keypoint noise its inliers show (px at 640) where
#: that is more, up to pnp.max_reproj_error (see docs/benchmarks.md)
LANDMARK_NOISE_THRESHOLD = 3.0


class CoarseStage:
    """Coarse for the :class:`~gsplatloc.localize.Localizer` (needs its ``map``, ``config``,
    ``device`` and :meth:`verify`)."""

    def _set_coarse_targets(self) -> None:
        """Descriptors [M,D] (unit) and world points [M,3] that Coarse matches against."""
        lm, which = self.map.landmarks, self.config.coarse_targets
        if which == "landmarks" and (lm is None or len(lm) == 0):
            raise GsplatlocError("this map has no landmarks (rebuild it with gsplatloc build-map, or use "
                                 "coarse_targets='gaussians')")
        self._coarse_pnp = self.config.pnp
        if which != "gaussians" and lm is not None and len(lm) > 0:
            self.coarse_targets = "landmarks"
            self._coarse_pnp = dataclasses.replace(self.config.pnp, max_reproj_error=LANDMARK_REPROJ_ERROR)
            self._match_feats = lm.desc.to(self.device).float()
            self._match_xyz = lm.xyz.detach().cpu().double().numpy()
            return
        self.coarse_targets = "gaussians"
        idx = (self.map.features.norm(dim=1) > 1e-8).nonzero()[:, 0]
        self._match_feats = normalize_features(self.map.features[idx])
        self._match_xyz = self.map.means[idx].detach().cpu().double().numpy()

    def correspondences(self, kp) -> tuple[np.ndarray, np.ndarray]:
        """Coarse's 2D-3D matches: query keypoints [M,2] (pixels) and the world points
        [M,3] of the landmarks or Gaussians their descriptors match."""
        m = match_descriptors(kp.descriptors, self._match_feats, ratio=self.config.ratio)
        return kp.keypoints[m.query_idx].cpu().double().numpy(), self._match_xyz[m.target_idx.cpu().numpy()]

    def coarse(self, kp, K: np.ndarray, width: int, height: int, timer: StageTimer, diag: dict,
               image: Optional[np.ndarray] = None) -> tuple[PnPResult, Optional[float]]:
        """Match keypoints to the map, PnP-RANSAC; returns (result, verification NCC).

        With verification on and a low inlier ratio, up to :data:`COARSE_HYPOTHESES` poses
        are found (each PnP on the matches the previous ones left out) and the one whose
        render agrees best with the query (NCC) wins: symmetric scenes (a box on a plain
        floor) otherwise give confident poses from the wrong side.
        """
        t0 = time.perf_counter()
        p2, p3 = self.correspondences(kp)
        t0 = timer.add("matching", t0)
        diag["num_matches"] = len(p2)
        res, pnp_cfg = self._coarse_pnp_solve(p2, p3, K, width, height, diag)
        timer.add("pnp", t0)
        diag["matches"] = Matches(p2, p3, pnp_cfg.max_reproj_error * pixel_scale(width, height))
        ncc = None
        if res.success and image is not None and self.config.verify_ncc is not None:
            ncc, res = self._best_hypothesis(res, pnp_cfg, p2, p3, K, width, height, timer, diag, image)
        diag["num_inliers"] = res.num_inliers
        diag["inlier_ratio"] = res.inlier_ratio
        return res, ncc

    def _coarse_pnp_solve(self, p2: np.ndarray, p3: np.ndarray, K: np.ndarray, width: int, height: int,
                          diag: dict) -> tuple[PnPResult, PnPConfig]:
        """PnP on the matches (p2 [M,2], p3 [M,3]) at the tight landmark threshold, the loose
        one where that fails, widened to the inliers' noise where it is more: (result, config)."""
        cfg = self.config
        pnp_cfg = self._coarse_pnp
        res = solve_pnp(p2, p3, K, width, height, pnp_cfg)
        if not res.success and pnp_cfg is not cfg.pnp:
            # a weak map's landmarks may be too imprecise for the tight threshold: the loose one
            pnp_cfg = cfg.pnp
            res = solve_pnp(p2, p3, K, width, height, pnp_cfg)
            diag["coarse_loose_threshold"] = True
        if res.success and pnp_cfg is not cfg.pnp:
            diag["coarse_noise_px"] = reprojection_sigma(res, p2, p3, K) / pixel_scale(width, height)
            thr = min(LANDMARK_NOISE_THRESHOLD * diag["coarse_noise_px"], cfg.pnp.max_reproj_error)
            if thr > pnp_cfg.max_reproj_error:  # noisier keypoints than the tight threshold admits
                wide = dataclasses.replace(pnp_cfg, max_reproj_error=thr)
                r2 = solve_pnp(p2, p3, K, width, height, wide)
                if r2.success:
                    res, pnp_cfg = r2, wide
                    diag["coarse_reproj_error"] = thr
        return res, pnp_cfg

    def _best_hypothesis(self, res: PnPResult, pnp_cfg: PnPConfig, p2: np.ndarray, p3: np.ndarray, K: np.ndarray,
                         width: int, height: int, timer: StageTimer, diag: dict,
                         image: np.ndarray) -> tuple[float, PnPResult]:
        """The verified best of ``res`` and the poses PnP finds on the matches it and the
        previous ones left out (while its inlier ratio is low): (NCC, result)."""
        hyps = [(self.verify(image, res.R, res.t, K, timer), res)]
        alive = ~res.inliers
        while len(hyps) < COARSE_HYPOTHESES and res.inlier_ratio < HYPOTHESES_BELOW_RATIO:
            idx = np.nonzero(alive)[0]
            t0 = time.perf_counter()
            r2 = solve_pnp(p2[idx], p3[idx], K, width, height, pnp_cfg)
            timer.add("pnp", t0)
            if not r2.success or r2.num_inliers < 0.5 * hyps[0][1].num_inliers:
                break
            full = np.zeros(len(p2), bool)
            full[idx[r2.inliers]] = True
            r2 = dataclasses.replace(r2, inliers=full)
            hyps.append((self.verify(image, r2.R, r2.t, K, timer), r2))
            alive &= ~full
        diag["coarse_hypotheses"] = [(round(h[0], 4), h[1].num_inliers) for h in hyps]
        return max(hyps, key=lambda h: h[0])

