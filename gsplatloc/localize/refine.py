"""The photometric warp inside the localizer: the query and a render at the warp's
resolution, Base's refinement, and Fine's use of it -- a gate that keeps the warped pose
only where the map's photometry explains the query, and the mean of Fine's pose with
Base's (and Coarse's where the photometry is not trusted)."""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import camera_center, orthonormalize, resize_intrinsics
from ..mapping.losses import aligned_mse
from .result import StageTimer
from .verify import MIN_VALID_PIXELS, scaled_size
from .warp import refine
from .warp_image import MIN_ALPHA, sharpness_ratio

#: smallest side of a downscaled query (the warp's resolution, max_side)
MIN_QUERY_SIDE = 32
#: Fine keeps its warped pose (fine_warp="auto") where the aligned render's PSNR reaches this (dB)
FINE_WARP_MIN_PSNR = 30.0
#: ... and skips the warp where the PSNR at Fine's own pose is this far below that already
FINE_WARP_SKIP_MARGIN = 1.5
#: ... but warps, as Base, where the query is at most this many times sharper than the map renders it
FINE_WARP_MAX_SHARPNESS = 1.5
#: where the photometry is not trusted, the Coarse pose joins Fine's mean when its centre lies
#: within this many times the Fine-Base centre distance of their midpoint
COARSE_JOIN_DISTANCE_RATIO = 1.5


def _mean_pose(*poses: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Mean of world-to-camera poses (R [3,3], t [3]): the centres' mean and the
    rotations' chordal mean (the rotation nearest the mean of the matrices)."""
    R = orthonormalize(sum(np.asarray(p[0], np.float64) for p in poses) / len(poses))
    C = sum(camera_center(*p) for p in poses) / len(poses)
    return R, -R @ C


class WarpStage:
    """The warp for the :class:`~gsplatloc.localize.Localizer` (needs its ``config``,
    ``device`` and ``_render``)."""

    def _at_warp_side(self, query: torch.Tensor, K: np.ndarray, width: int, height: int):
        """The query [H,W,3] and K resized (area) to ``warp_max_side`` when larger:
        (query, K, width, height)."""
        side = self.config.warp_max_side
        if not side or max(width, height) <= side:
            return query, K, width, height
        w2, h2 = scaled_size(width, height, side / max(width, height), MIN_QUERY_SIDE)
        query = F.interpolate(query.permute(2, 0, 1)[None], (h2, w2), mode="area")[0].permute(1, 2, 0)
        return query, resize_intrinsics(K, width, height, w2, h2), w2, h2

    def warp_reference(self, query: torch.Tensor, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                       height: int, timer: StageTimer):
        """The query [H,W,3] and K at ``warp_max_side`` and the map's render there at (R, t):
        (query, K, width, height, RenderOutput), what :meth:`warp` and
        :meth:`aligned_psnr` compare."""
        t0 = time.perf_counter()
        query, K, w2, h2 = self._at_warp_side(query, K, width, height)
        out = self._render(R, t, K, w2, h2, features=False)
        timer.add("render", t0)
        return query, K, w2, h2, out

    def warp(self, query: torch.Tensor, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
             timer: StageTimer, diag: dict, record: bool = False, reference=None) -> tuple[np.ndarray, np.ndarray]:
        """Photometric refinement at ``warp_max_side``; query [H,W,3] float in [0,1].
        ``reference``: this pose's :meth:`warp_reference` when already rendered."""
        query, K, width, height, out = reference or self.warp_reference(query, R, t, K, width, height, timer)
        t0 = time.perf_counter()
        wcfg = dataclasses.replace(self.config.warp, record=record) if record else self.config.warp
        T = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=self.device)  # noqa: E731
        res = refine(query, out.rgb.clamp(0, 1), out.depth, out.alpha, T(K), T(R), T(t), wcfg)
        timer.add("refine", t0)
        diag["warp_loss"] = res.loss
        diag["warp_initial_loss"] = res.initial_loss
        diag["warp_iterations"] = res.iterations
        diag["warp_pixels"] = res.num_pixels
        if record:
            diag["warp_history"] = [(a.double().cpu().numpy(), b.double().cpu().numpy()) for a, b in res.history]
            diag["warp_reference"] = out
        return res.R.double().cpu().numpy(), res.t.double().cpu().numpy()

    def aligned_psnr(self, query: torch.Tensor, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                     timer: StageTimer, reference=None) -> float:
        """PSNR (dB) of the render at (R, t) against the query [H,W,3] in [0,1], at the
        warp's resolution, over the pixels the map covers (alpha >= the warp's
        MIN_ALPHA), after a per-channel gain and bias fit (exposure): how well the map's
        photometry explains this query once aligned. No ground truth involved.
        ``reference``: this pose's :meth:`warp_reference` when already rendered."""
        query, K, width, height, out = reference or self.warp_reference(query, R, t, K, width, height, timer)
        ok = out.alpha >= MIN_ALPHA
        if int(ok.sum()) < MIN_VALID_PIXELS:
            return float("-inf")
        mse = aligned_mse(out.rgb.clamp(0, 1)[ok], query.to(out.rgb.device)[ok])
        return -10.0 * float(np.log10(max(mse, 1e-12)))

    def sharpness_ratio(self, query: torch.Tensor, reference) -> float:
        """How much sharper the query [H,W,3] in [0,1] is than the map's render of it
        (``reference``: a :meth:`warp_reference`), by :func:`gsplatloc.localize.warp_image.sharpness_ratio`
        on the pixels the map covers (alpha >= the warp's MIN_ALPHA). Sensor noise and
        detail the map lacks raise it; alignment barely moves it (no ground truth
        involved). nan when the map covers too few pixels."""
        query, _, _, _, out = reference
        return sharpness_ratio(query.to(out.rgb.device), out.rgb.clamp(0, 1), out.alpha, MIN_ALPHA, MIN_VALID_PIXELS)

    def _gated_warp(self, gate: bool, query: torch.Tensor, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                    height: int, timer: StageTimer, d: dict, record: bool) -> tuple[np.ndarray, np.ndarray]:
        """The warp from (R, t); with ``gate`` (Fine, fine_warp="auto") it runs as Base's where
        the query is no sharper than the map renders it, else it is skipped where the PSNR at
        (R, t) is already far below :data:`FINE_WARP_MIN_PSNR` and undone where the warped
        pose's is below it (``fine_warp_kept`` / ``fine_warp_skipped`` in ``d``)."""
        ref = self.warp_reference(query, R, t, K, width, height, timer)
        if gate:
            d["warp_sharpness_ratio"] = self.sharpness_ratio(query, ref)
            if d["warp_sharpness_ratio"] <= FINE_WARP_MAX_SHARPNESS:
                gate = False  # the map renders what the camera sees: warp, as Base
        if gate:
            d["warp_psnr_before"] = self.aligned_psnr(query, R, t, K, width, height, timer, reference=ref)
            if d["warp_psnr_before"] < FINE_WARP_MIN_PSNR - FINE_WARP_SKIP_MARGIN:
                d["fine_warp_kept"] = False
                d["fine_warp_skipped"] = True
                return R, t
        Rw, tw = self.warp(query, R, t, K, width, height, timer, d, record=record, reference=ref)
        if gate:
            d["warp_psnr"] = self.aligned_psnr(query, Rw, tw, K, width, height, timer)
            d["fine_warp_kept"] = d["warp_psnr"] >= FINE_WARP_MIN_PSNR
            if not d["fine_warp_kept"]:
                return R, t
        return Rw, tw

    def _fine_mean(self, query: torch.Tensor, own: tuple, start: tuple, K: np.ndarray, width: int, height: int,
                   timer: StageTimer, d: dict) -> tuple[tuple, tuple[np.ndarray, np.ndarray]]:
        """The mean of Fine's own pose and Base's (the warp from the ``start`` pose), and of
        ``start`` too where Fine's warp was gated off and ``start`` agrees with the two:
        (Base's pose, the mean pose)."""
        base = self.warp(query, *start, K, width, height, timer, {})
        poses = [own, base]
        if d.get("fine_warp_kept") is False:  # the photometry is not trusted
            C_own, C_base = camera_center(*own), camera_center(*base)
            off = float(np.linalg.norm(camera_center(*start) - 0.5 * (C_own + C_base)))
            d["fine_coarse_offset"] = off / max(float(np.linalg.norm(C_own - C_base)), 1e-12)
            if d["fine_coarse_offset"] <= COARSE_JOIN_DISTANCE_RATIO:
                poses.append(start)
        d["fine_mean_of"] = len(poses)
        return base, _mean_pose(*poses)
