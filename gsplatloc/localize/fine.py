"""Fine: render-and-match from the Coarse pose. At each iteration's pose the query's
keypoints are matched either to the map's landmarks projected there (guided matching)
or to a rendered feature map (the paper), then PnP-RANSAC; a step is kept inside a trust
region and where the photometric verification does not drop."""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import GsplatlocError
from ..geometry import camera_center, resize_intrinsics, rotation_angle_deg
from ..util.constants import REFERENCE_SIDE_PX
from .guided import guided_matches, project_points
from .matching import match_descriptors
from .pnp import PnPResult, solve_pnp
from .result import StageTimer
from .verify import MIN_VALID_PIXELS, NCC_DROP_TOLERANCE, VERIFY_SCALE, scaled_size

#: query keypoints for guided matching (Coarse uses the first top_k of them)
FINE_TOP_K = 4096
#: guided search radius per iteration (px at 640; the last repeats); the first must cover the start pose's error
FINE_RADIUS_PX = (24.0, 12.0, 4.0)
#: smallest cosine similarity of a guided match
FINE_LANDMARK_SIMILARITY = 0.7
#: PnP threshold (px at 640) on the guided matches
FINE_LANDMARK_REPROJ_ERROR = 5.0
#: the occlusion depth is re-rendered unless no surface point shifts by this many of its pixels
FINE_DEPTH_REUSE_PX = 0.25
#: feature maps are rendered at this fraction of the query size (Fine against features)
FINE_FEATURE_SCALE = 0.5
#: PnP threshold (px at 640) on the rendered-feature matches
FINE_FEATURE_REPROJ_ERROR = 6.0
#: rendered opacity a feature-map pixel needs to be matched
FINE_MIN_ALPHA = 0.9
#: Fine stops when a step moves the camera less than this x the scene extent ...
FINE_STOP_TRANSLATION = 1e-4
#: ... and rotates it less than this (degrees)
FINE_STOP_ROTATION_DEG = 0.01
#: trust region of one step: x the scene extent ...
FINE_MAX_MOVE = 0.1
#: ... and degrees
FINE_MAX_ROTATION_DEG = 10.0


def _shift_px(a: tuple, b: tuple, K: np.ndarray, depth: np.ndarray) -> float:
    """Upper bound (small motions) of how far, in pixels of a render with intrinsics K
    [3,3] and depth [h,w] (0 = empty) at pose a = (R, t), a surface point at the render's
    5th-percentile depth or farther moves when the camera goes to pose b: f (angle +
    |centre shift| / z). inf without a surface."""
    z = depth[depth > 0]
    if z.size == 0:
        return float("inf")
    z_near = float(np.percentile(z, 5))
    dt = float(np.linalg.norm(camera_center(*a) - camera_center(*b)))
    ang = np.radians(rotation_angle_deg(a[0], b[0]))
    return float(max(K[0, 0], K[1, 1]) * (ang + dt / max(z_near, 1e-12)))


class FineStage:
    """Fine for the :class:`~gsplatloc.localize.Localizer` (needs its ``map``, ``config``,
    ``extent``, ``_render`` and :meth:`verify`)."""

    @property
    def fine_matching(self) -> str:
        """What Fine matches against with this map: "landmarks" or "features"."""
        m = self.config.fine_matching
        if m == "auto":
            lm = self.map.landmarks
            return "landmarks" if lm is not None and len(lm) > 0 else "features"
        return m

    def fine(self, kp, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
             timer: StageTimer, diag: dict, image: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Fine: iterate render -> match -> PnP from (R, t); returns (R, t, inliers).

        ``kp`` are the query's Fine keypoints (:data:`FINE_TOP_K`). Matching is against the
        landmarks projected at the current pose (:meth:`fine_landmarks`) or against the
        rendered feature map (:meth:`fine_features`, the paper), see ``fine_matching``."""
        diag["fine_matching"] = self.fine_matching
        if self.fine_matching == "landmarks":
            if self.map.landmarks is None or len(self.map.landmarks) == 0:
                raise GsplatlocError("this map has no landmarks (rebuild it with gsplatloc build-map, or use "
                                     "fine_matching='features')")
            return self.fine_landmarks(kp, R, t, K, width, height, timer, diag, image)
        return self.fine_features(kp, R, t, K, width, height, timer, diag, image)

    @functools.cached_property
    def _fine_targets(self) -> tuple[np.ndarray, torch.Tensor]:
        """World points [M,3] (float64) and unit descriptors [M,D] (CPU) of the landmarks."""
        lm = self.map.landmarks
        return lm.xyz.detach().cpu().double().numpy(), lm.desc.detach().cpu().float()

    def _fine_step_ok(self, res: PnPResult, R: np.ndarray, t: np.ndarray, diag: dict) -> Optional[tuple]:
        """(centre shift, rotation in degrees) of a successful PnP step from (R, t) inside
        the trust region, else None (with ``fine_rejected`` in ``diag``)."""
        dt = np.linalg.norm(camera_center(res.R, res.t) - camera_center(R, t))
        dr = rotation_angle_deg(res.R, R)
        if dt > FINE_MAX_MOVE * self.extent or dr > FINE_MAX_ROTATION_DEG:
            diag["fine_rejected"] = f"moved {dt:.3g} units / {dr:.2f} deg"
            return None
        return dt, dr

    def _fine_converged(self, dt: float, dr: float) -> bool:
        """Whether a step this small ends Fine."""
        return dt < FINE_STOP_TRANSLATION * self.extent and dr < FINE_STOP_ROTATION_DEG

    def _occlusion_depth(self, cache: dict, R: np.ndarray, t: np.ndarray, K4: np.ndarray, w4: int, h4: int):
        """The depth [h4,w4] (0 = empty) that hides landmarks at (R, t): the one in ``cache``
        when the pose moved less than :data:`FINE_DEPTH_REUSE_PX` of its pixels, else a new render."""
        depth = cache.get("depth")
        if depth is None or _shift_px(cache["at"], (R, t), K4, depth) >= FINE_DEPTH_REUSE_PX:
            out = self._render(R, t, K4, w4, h4, features=False)
            cache["depth"] = torch.where(out.alpha > 0.5, out.depth, torch.zeros_like(out.depth)).cpu().numpy()
            cache["at"] = (R, t)
        else:
            cache["reused"] = cache.get("reused", 0) + 1
        return cache["depth"]

    def _guided(self, i: int, kp_uv: np.ndarray, kp_desc: torch.Tensor, R: np.ndarray, t: np.ndarray,
                K: np.ndarray, width: int, height: int, depth: np.ndarray, K4: np.ndarray):
        """Iteration ``i``'s guided matches at (R, t): (pixels [M,2], world points [M,3],
        landmarks visible)."""
        lm_xyz, lm_desc = self._fine_targets
        vis, uv = project_points(lm_xyz, R, t, K, width, height, depth, K4)
        radius = FINE_RADIUS_PX[min(i, len(FINE_RADIUS_PX) - 1)] * max(width, height) / REFERENCE_SIDE_PX
        qi, li, _ = guided_matches(kp_uv, kp_desc, uv, lm_desc[torch.from_numpy(vis)], radius,
                                   min_similarity=FINE_LANDMARK_SIMILARITY)
        return kp_uv[qi], lm_xyz[vis[li]], len(vis)

    def fine_landmarks(self, kp, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                       timer: StageTimer, diag: dict, image: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Render-and-match against the landmarks: at the current pose render depth,
        project the landmarks not hidden behind it, match every keypoint against those
        within the iteration's radius (:func:`guided.guided_matches`), PnP-RANSAC with a
        tight threshold; repeat with the next radius until the pose stops moving.

        A step is accepted inside the trust region; with ``image``, the final pose must
        not score lower than the start in the photometric verification."""
        w4, h4 = scaled_size(width, height, VERIFY_SCALE)
        K4 = resize_intrinsics(K, width, height, w4, h4)
        pnp_cfg = dataclasses.replace(self.config.pnp, max_reproj_error=FINE_LANDMARK_REPROJ_ERROR)
        kp_uv = kp.keypoints.detach().cpu().double().numpy()
        kp_desc = kp.descriptors.detach().cpu().float()
        start, n_inl = (R, t), diag.get("num_inliers", 0)
        its, geo, steps, cache = 0, None, [], {}
        for i in range(self.config.fine_iterations):
            t0 = time.perf_counter()
            depth = self._occlusion_depth(cache, R, t, K4, w4, h4)
            t0 = timer.add("render", t0)
            p2, p3, n_vis = self._guided(i, kp_uv, kp_desc, R, t, K, width, height, depth, K4)
            t0 = timer.add("matching", t0)
            res = solve_pnp(p2, p3, K, width, height, pnp_cfg)
            timer.add("pnp", t0)
            its += 1
            steps.append((n_vis, len(p2), res.num_inliers))
            if not res.success:
                diag["fine_rejected"] = res.reason
                break
            step = self._fine_step_ok(res, R, t, diag)
            if step is None:
                break
            R, t, n_inl = res.R, res.t, res.num_inliers
            geo = (p3[res.inliers], p2[res.inliers])
            if i + 1 >= len(FINE_RADIUS_PX) and self._fine_converged(*step):
                break
        if image is not None and self.config.verify_ncc is not None and geo is not None:
            if not self._fine_verified(image, start, (R, t), K, timer, diag):
                (R, t), n_inl, geo = start, diag.get("num_inliers", 0), None
        diag["fine_iterations"] = its
        diag["fine_depth_reused"] = cache.get("reused", 0)  # iterations that took the previous occlusion depth
        diag["fine_steps"] = steps  # (landmarks visible, guided matches, PnP inliers) per iteration
        diag["fine_inliers"] = n_inl
        diag["fine_matches"] = geo
        return R, t, n_inl

    def _fine_verified(self, image: np.ndarray, start: tuple, end: tuple, K: np.ndarray, timer: StageTimer,
                       diag: dict) -> bool:
        """Whether the pose ``end`` scores at most :data:`NCC_DROP_TOLERANCE` below ``start``
        in the photometric verification (Coarse's score serves for ``start`` when known)."""
        ncc0 = diag.get("verify_ncc")
        if ncc0 is None:
            ncc0 = self.verify(image, *start, K, timer)
        ncc = self.verify(image, *end, K, timer)
        if ncc < ncc0 - NCC_DROP_TOLERANCE:
            diag["fine_rejected"] = f"verification dropped {ncc0:.3f} -> {ncc:.3f}"
            return False
        return True

    def _feature_matches(self, kp, R: np.ndarray, t: np.ndarray, Ks: np.ndarray, ws: int, hs: int,
                         timer: StageTimer):
        """Keypoints matched to the feature map rendered at (R, t) with Ks [3,3], ws x hs:
        (pixels [M,2], world points [M,3] back-projected by the rendered depth), or None
        when too few pixels are rendered."""
        t0 = time.perf_counter()
        out = self._render(R, t, Ks, ws, hs, features=True)
        t0 = timer.add("render", t0)
        valid = ((out.alpha > FINE_MIN_ALPHA) & (out.depth > 0)).reshape(-1)
        idx = valid.nonzero()[:, 0]
        if idx.numel() < MIN_VALID_PIXELS:
            return None
        fmap = F.normalize(out.features.reshape(-1, out.features.shape[-1])[idx], dim=-1)
        m = match_descriptors(kp.descriptors, fmap, ratio=self.config.ratio)
        pix = idx[m.target_idx]
        u = (pix % ws).double() + 0.5
        v = torch.div(pix, ws, rounding_mode="floor").double() + 0.5
        z = out.depth.reshape(-1)[pix].double()
        Xc = torch.stack([(u - Ks[0, 2]) / Ks[0, 0] * z, (v - Ks[1, 2]) / Ks[1, 1] * z, z], -1).cpu().numpy()
        Xw = (Xc - t) @ R  # R^T (Xc - t)
        p2 = kp.keypoints[m.query_idx].cpu().double().numpy()
        timer.add("matching", t0)
        return p2, Xw

    def fine_features(self, kp, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                      timer: StageTimer, diag: dict, image: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Feature-based refinement: render features + depth, match, back-project, PnP.

        A PnP result is accepted only inside a trust region around the current pose and,
        with ``image``, if the photometric verification score does not drop."""
        w2, h2 = scaled_size(width, height, FINE_FEATURE_SCALE)
        Ks = resize_intrinsics(K, width, height, w2, h2)
        pnp_cfg = dataclasses.replace(self.config.pnp, max_reproj_error=FINE_FEATURE_REPROJ_ERROR)
        n_inl, its, geo = diag.get("num_inliers", 0), 0, None
        verify = image is not None and self.config.verify_ncc is not None
        ncc_now = diag.get("verify_ncc")  # Coarse's score; computed here after a prior
        if verify and ncc_now is None:
            ncc_now = self.verify(image, R, t, K, timer)
        for _ in range(self.config.fine_iterations):
            found = self._feature_matches(kp, R, t, Ks, w2, h2, timer)
            if found is None:
                break
            p2, Xw = found
            t0 = time.perf_counter()
            res = solve_pnp(p2, Xw, K, width, height, pnp_cfg)
            timer.add("pnp", t0)
            its += 1
            step = self._fine_step_ok(res, R, t, diag) if res.success else None
            if step is None:
                break
            if verify:
                ncc = self.verify(image, res.R, res.t, K, timer)
                if ncc < ncc_now - NCC_DROP_TOLERANCE:
                    diag["fine_rejected"] = f"verification dropped {ncc_now:.3f} -> {ncc:.3f}"
                    break
                ncc_now = ncc
            R, t, n_inl = res.R, res.t, res.num_inliers
            geo = (Xw[res.inliers], p2[res.inliers])
            if self._fine_converged(*step):
                break
        diag["fine_iterations"] = its
        diag["fine_inliers"] = n_inl
        diag["fine_matches"] = geo  # (world points [M,3], query pixels [M,2]) of the last PnP's inliers
        return R, t, n_inl
