"""The localizer: Coarse (XFeat -> Gaussians -> PnP), Fine (rendered features -> PnP)
and Base (photometric warp refinement), as in GSplatLoc (docs/architecture.md).

    loc = Localizer(GaussianMap.load("MAP"), device="cpu")
    res = loc.localize(image_rgb_uint8, K, variant="base")
    if res.localized: R, t = res.R, res.t   # world-to-camera

Variants: ``coarse`` = step 1; ``base`` = 1 + warp; ``fine`` = 1 + feature refinement + warp.
A ``prior`` pose skips the coarse stage (tracking, or refining another method's pose).
"""
from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import GsplatlocError
from ..features import get_extractor, image_to_tensor
from ..features.xfeat import Keypoints
from ..geometry import (camera_center, orthonormalize, resize_intrinsics, rot90_camera, rotation_angle_deg,
                        rotmat_to_quat)
from ..mapping.gaussians import GaussianMap
from ..mapping.losses import aligned_mse
from ..util import resolve_device
from ..util.config import ConfigError, check_config
from ..util.constants import REFERENCE_SIDE_PX
from .matching import match_descriptors, normalize_features
from .pnp import PnPConfig, PnPResult, pixel_scale, reprojection_sigma, solve_pnp
from .warp import WarpConfig, refine, sharpness_ratio

VARIANTS = ("coarse", "base", "fine")
STAGES = ("features", "matching", "pnp", "render", "refine", "total")


#: a Fine step is refused when it lowers the photometric verification NCC by more than this
NCC_DROP_TOLERANCE = 0.02
#: fewer rendered pixels than this (alpha and depth valid) and a render is not scored / matched
MIN_VALID_PIXELS = 50
#: smallest side of a downscaled query (warp, max_side) and of a low-resolution render
MIN_QUERY_SIDE, MIN_RENDER_SIDE = 32, 16
#: local grey-level deviation below which a query pixel counts as blank (half a grey level)
CONTENT_MIN_STD = 0.5 / 255.0
#: quarter turns (counter-clockwise) of the query tried by the roll search
ROLL_QUARTER_TURNS = (1, 2, 3)


def query_content_mask(grey: torch.Tensor, window: int = 5, min_std: float = CONTENT_MIN_STD) -> torch.Tensor:
    """[H,W] bool: pixels whose ``window`` x ``window`` neighbourhood in the grey image
    [H,W] (0..1) varies by more than ``min_std``; flat fills (constant grey of a truncated
    decode, saturated or black areas) are False."""
    x = grey[None, None].float()
    pad = window // 2
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    mean = F.avg_pool2d(xp, window, stride=1)
    var = (F.avg_pool2d(xp * xp, window, stride=1) - mean * mean).clamp_min(0)
    return (var.sqrt() > min_std)[0, 0]


@dataclass
class LocalizerConfig:
    top_k: int = 1000  # XFeat keypoints per query (the paper's setting)
    max_side: Optional[int] = None  # queries are resized to this longer side (None: the map's feature resolution)
    min_opacity: float = 0.0  # Gaussians below this opacity are not matched against
    min_similarity: float = -1.0
    # Lowe's ratio on cosine distances; measured on tum_fr3_cabinet coarse: 2.81 cm median
    # with 0.95 vs 3.50 cm without (generated room: no change); the paper uses none
    ratio: Optional[float] = 0.95
    mutual: bool = False
    pnp: PnPConfig = field(default_factory=lambda: PnPConfig(min_inliers=20, min_inlier_ratio=0.03))
    # photometric verification of the coarse pose: zero-mean NCC of the grey query and a
    # render at ``verify_scale`` of its size; measured on tum_fr3_cabinet: true poses
    # >= 0.82 (up to 25 cm off), unrelated images and gross failures <= 0.15
    verify_ncc: Optional[float] = 0.5
    verify_scale: float = 0.25
    coarse_hypotheses: int = 3  # poses tried when the best has < hypotheses_below_ratio inliers
    hypotheses_below_ratio: float = 0.3
    fine_iterations: int = 5  # the paper's setting
    fine_scale: float = 0.5  # feature maps for Fine are rendered at this fraction of the query size
    fine_reproj_error: float = 6.0  # PnP threshold for Fine's better matches (px at 640, scaled like coarse)
    fine_min_alpha: float = 0.9
    fine_stop_translation: float = 1e-4  # stop Fine when the pose moves less than this x scene extent ...
    fine_stop_rotation_deg: float = 0.01  # ... and rotates less than this
    fine_max_move: float = 0.1  # trust region of one Fine step: x scene extent ...
    fine_max_rotation_deg: float = 10.0  # ... and degrees
    # Fine against landmarks re-renders the occlusion depth at each iteration's pose unless
    # the pose moved so little that no surface point (at the render's 5th-percentile depth
    # or farther) shifts by this many pixels of that render (1/4 of the query size): then
    # the previous depth serves again (0: always re-render). Its occlusion test has a 5 %
    # depth tolerance; a sub-pixel shift changes which landmarks it hides only at depth
    # edges. Measured (first 6 queries of each dev scene): the later iterations' shifts are
    # 0.02-0.3 px on ngp_fox (2-3 of 4 depth renders reused), 0.01-0.6 on strecha, 0.14-4
    # on tum (1-2 reused); Fine median cm / deg the same to 0.04 cm (ngp_fox 0.156 / 0.012
    # -> 0.155 / 0.017: one query's rotation crosses the median), ngp_fox -0.1 s per query
    fine_depth_reuse_px: float = 0.25
    # Fine: keep its last inlier 2D-3D matches as a reprojection term in the warp (off by
    # default: Fine median on tum_fr3_cabinet 2.21 -> 1.65 cm with it, but on ngp_fox, whose
    # map renders held-out views at 32 dB, 0.21 -> 0.62: a good map's photometry beats
    # keypoint matches, and the term pulls the pose off them)
    fine_geometric: bool = False
    # what Fine matches the query against at its current pose: the map's landmarks
    # projected there (guided: each keypoint only against landmarks within
    # fine_radius_px of it, not hidden behind the rendered surface), or the rendered
    # feature map (the paper); "auto" = landmarks when the map has them
    fine_matching: Literal["auto", "landmarks", "features"] = "auto"
    fine_top_k: int = 4096  # query keypoints for guided matching (Coarse uses the first top_k)
    # search radius per iteration (px at 640; the last repeats). The first radius must
    # cover the start pose's error: from the room's truth moved 5 cm / 1 deg (about 20 px
    # at 640) the earlier (12, 6, 4) matched wrong neighbours and ended 2.9 and 3.2 cm off
    # on two of five test-room builds (single queries 10-15 cm, worse than the start);
    # (24, 12, 4): 1.4 and 0.9 cm. Fine median cm / deg, (12, 6, 4) -> (24, 12, 4), on the
    # AVX2 machine's 640 px maps: tum_fr3_cabinet 1.19 / 0.580 -> 1.21 / 0.541, ngp_fox
    # 0.171 / 0.018 -> 0.171 / 0.019, demo room 0.571 / 0.129 -> 0.576 / 0.134; (24, 12,
    # 6, 4): 1.27 / 0.648, 0.179 / 0.019, 0.527 / 0.131, one iteration more
    fine_radius_px: tuple = (24.0, 12.0, 4.0)
    # smallest cosine of a guided match. Measured (Fine median cm / deg on maps rebuilt after
    # the compiled projection; tum_fr3_cabinet, strecha_entry-P10, ngp_fox, demo room):
    # 0.6: 1.153 / 0.521, 1.804 / 0.039, 0.227 / 0.027, 0.421 / 0.108; 0.7: 0.895 / 0.512,
    # 1.727 / 0.034, 0.221 / 0.028, 0.437 / 0.113 (taken); 0.8: 1.025 / 0.502, 1.899 / 0.037,
    # 0.228 / 0.027, 0.413 / 0.111; 0.7 with radii (12, 6, 4, 3): 0.902, 1.68, 0.212, 0.476
    fine_landmark_similarity: float = 0.7
    # ratio test among a keypoint's candidates (None: off) and the PnP threshold (px at
    # 640) on the guided matches. Measured (Fine median cm / deg; tum_fr3_cabinet,
    # strecha_entry-P10, ngp_fox): 3 px + ratio 0.95: 1.53 / 0.654, 1.89 / 0.040, 0.239 /
    # 0.027; 5 px + 0.95: 1.16 / 0.547, 1.75 / 0.036, 0.254 / 0.030; 8 px + 0.95: 1.40,
    # 1.83, 0.270; 3 px, no ratio: 1.38 / 0.595, 1.85 / 0.041, 0.219 / 0.029; 5 px, no
    # ratio: 1.05 / 0.494, 1.72 / 0.025, 0.242 / 0.030 (taken)
    fine_landmark_ratio: Optional[float] = None
    fine_landmark_reproj_error: float = 5.0
    # which landmarks Fine matches: all, or only those triangulated from several views
    # (not those placed by the rendered depth). Measured (Fine median cm, all /
    # triangulated) on maps with sparse depth supervision: ngp_fox 0.239 / 0.276,
    # strecha_entry-P10 1.89 / 2.09, tum_fr3_cabinet 1.53 / 1.54; without it (rendered
    # depth 8-16% off) triangulated won on ngp_fox (0.88 vs 0.95) and strecha (0.93 vs 3.45)
    fine_landmark_set: Literal["triangulated", "all"] = "all"
    # Fine ends with the photometric warp (Base's refinement): "on", "off", or "auto" =
    # the warped pose is kept only where the map's photometry explains the query well
    # (aligned PSNR >= fine_warp_min_psnr, see Localizer.aligned_psnr), else Fine's
    # matched pose. Measured (median cm, Fine without / with the warp / auto):
    # strecha_entry-P10 0.93 / 7.02 / 0.93, ngp_fox 0.88 / 0.47 / 0.47, tum_fr3_cabinet
    # 2.12 / 2.63 / 1.98, generated test room 6.5 / 1.23 / 1.23. Fine against the rendered
    # feature map (no landmarks, the paper) always warps.
    fine_warp: Literal["auto", "on", "off"] = "auto"
    fine_warp_min_psnr: float = 30.0
    # "auto" first scores the render at Fine's own pose (the warp's reference render, so no
    # extra render) and skips the warp when that PSNR is below fine_warp_min_psnr minus
    # this margin. On the dev scenes' 640 px maps the warp raised it by at most 1.1 dB (29
    # queries), so every skipped warp was one the gate undid: the same poses, Fine per
    # query 0.90 -> 0.47 s (tum_fr3_cabinet), 0.85 -> 0.38 s (strecha_entry-P10). On the
    # generated room one query of 18 gains 4.1 dB (26.2 -> 30.3) and now stays at its
    # matched pose (room Fine 0.437 -> 0.466 cm). None: always warp, then gate
    fine_warp_skip_margin: Optional[float] = 1.5
    # ... and "auto" also warps, keeping the warp's pose whatever the PSNR, where the query
    # is no sharper than the map renders it: its sharpness (Localizer.sharpness_ratio, at
    # Fine's pose) at most this many times the render's; None = the PSNR gate alone.
    # Measured at the true poses: strecha_entry-P10 0.91-1.09 (aligned PSNR ~26 dB: the
    # PSNR gate had kept the warp off, yet Base beat Fine there), ngp_fox 1.0-1.75, the
    # generated room 1.03-1.34, tum_fr3_cabinet 1.8-4.2 (noisy Kinect frames, where the
    # warp hurts). With 1.5: strecha Fine per query x0.77 / x0.86 (12 queries, 4 builds; 9
    # better), the room's Fine 0.49 -> 0.46 cm, ngp_fox and TUM unchanged (README)
    fine_warp_max_sharpness: Optional[float] = 1.5
    # Fine's pose is the mean of its own refined pose and Base's (the warp from the Coarse
    # pose, run inside Fine): centres averaged, rotations by their chordal mean. The two
    # refinements' errors are partly independent: per query against Fine alone strecha
    # x0.79 / x0.84, ngp_fox x0.93 / x0.93, tum x0.99 (rotation x0.89), the generated room
    # x1.02 (README "What changed"), for one more warp (+0.2-0.3 s)
    fine_mean_with_base: bool = True
    # ... and where Fine's own warp was gated off (skipped or undone by the PSNR gate: the
    # map's photometry does not explain the query), the Coarse pose joins the mean as a
    # third estimate if it agrees with the other two: its centre within this many times
    # their centres' distance of their midpoint (a Coarse far off them is left out); None =
    # never. Measured over the queries whose warp was gated off (per query against the
    # mean of two; README "What changed"): tum_fr3_cabinet, 2 builds, 28 queries: always
    # x0.92 / x0.92, agreeing within 1.5 x0.94 / x0.94, within 1 x0.97 / x0.99; the
    # generated test room's 400-iteration maps, 8 builds, 5 queries: always x1.72 / x1.84
    # (a Coarse 6.8 cm off where the others are 2), within 1.5 or 1 x1.00 / x1.00, within 2
    # x1.23. Medians tum 1.044 / 0.573 -> 0.869 / 0.548 and 0.855 / 0.518 -> 0.789 / 0.488
    # (before landmark_noise_threshold below)
    fine_mean_with_coarse: Optional[float] = 1.5
    # ... the joint optimum kept only if it raises the photometric loss by at most this
    # fraction (measured: 0.90-1.15 on tum_fr3_cabinet, > 2.0 on a 400-iteration map whose
    # rendered features pull Fine off)
    geo_tolerance: float = 0.25
    warp: WarpConfig = field(default_factory=WarpConfig)
    # the warp runs at the resolution the map was trained to reproduce (its renders are
    # sharpest there): None = the map's training render side; measured on the generated
    # room (map trained at 320 px): 0.59 cm median at 320 px vs. 0.93 cm at 640 px
    warp_max_side: Optional[int] = None
    # what Coarse matches against: the map's landmarks when it has them ("auto"), or the
    # Gaussians' own features (the paper)
    coarse_targets: Literal["auto", "landmarks", "gaussians"] = "auto"
    # PnP inlier threshold (px at 640, scaled like pnp.max_reproj_error) when Coarse matches
    # landmarks, which are precise enough for a tight one (None: pnp.max_reproj_error)
    landmark_reproj_error: Optional[float] = 4.0
    # ... widened to this many times the keypoint noise its inliers show (pnp.reprojection_sigma,
    # px at 640) where that is more, up to pnp.max_reproj_error; None = fixed. Measured noise
    # sigma at 4 px: tum_fr3_cabinet 1.8-2.3 px (blurred Kinect frames), ngp_fox 0.8-1.7,
    # strecha_entry-P10 0.65-1.0. Coarse median cm / deg with 3 (README "What changed"): tum
    # 1.145 / 0.551 -> 1.038 / 0.558 and 0.984 / 0.560 -> 0.906 / 0.493 (two builds; per query
    # x0.82, x0.78), strecha and ngp_fox unchanged; 3.5 moves one ngp_fox query (0.345 ->
    # 0.376 cm); Base x0.99, x0.98, Fine x1.03 / x1.04 and x0.95 / x1.03 (translation /
    # rotation), the demo room unchanged; on the 400-iteration test maps of the room, whose
    # landmarks are imprecise rather than its keypoints noisy, Coarse worse on 5 of 8 builds.
    # The same for Fine's PnP (3 sigma): tum Fine per query x1.05, x1.10: not taken
    landmark_noise_threshold: Optional[float] = 3.0
    # when Coarse fails on the upright query, try it turned by 90/180/270 degrees (XFeat is
    # not rotation invariant; a phone held in portrait); needs verification (verify_ncc)
    roll_search: bool = True
    backend: str = "auto"  # render backend, see gsplatloc.render.resolve_backend

    def __post_init__(self) -> None:
        check_config(self, integers=("top_k", "max_side", "coarse_hypotheses", "fine_iterations", "warp_max_side",
                                     "fine_top_k"),
                     positive=("top_k", "max_side", "verify_scale", "coarse_hypotheses", "fine_scale",
                               "fine_reproj_error", "fine_max_move", "fine_max_rotation_deg", "warp_max_side",
                               "landmark_reproj_error", "fine_top_k", "fine_landmark_reproj_error",
                               "landmark_noise_threshold"),
                     nonnegative=("fine_iterations", "fine_stop_translation", "fine_stop_rotation_deg", "min_opacity",
                                  "fine_depth_reuse_px",
                                  "fine_warp_skip_margin", "fine_warp_max_sharpness", "fine_mean_with_coarse",
                                  "geo_tolerance"),
                     unit=("ratio", "fine_min_alpha", "hypotheses_below_ratio", "verify_scale", "fine_scale",
                           "fine_landmark_ratio"))
        radii = tuple(self.fine_radius_px)
        if not radii or any(isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0 for r in radii):
            raise ConfigError(f"LocalizerConfig.fine_radius_px = {self.fine_radius_px!r}: expected positive radii")
        if not -1.0 <= self.fine_landmark_similarity <= 1.0:
            raise ConfigError(f"LocalizerConfig.fine_landmark_similarity = {self.fine_landmark_similarity}: "
                              "must be in [-1, 1]")
        if not -1.0 <= self.min_similarity <= 1.0:
            raise ConfigError(f"LocalizerConfig.min_similarity = {self.min_similarity}: must be in [-1, 1]")
        if self.verify_ncc is not None and not -1.0 <= self.verify_ncc <= 1.0:
            raise ConfigError(f"LocalizerConfig.verify_ncc = {self.verify_ncc}: must be in [-1, 1] or None")
        from ..render.rasterize import BACKENDS

        if self.backend not in BACKENDS:
            raise ConfigError(f"LocalizerConfig.backend = {self.backend!r}: expected one of {', '.join(BACKENDS)}")


@dataclass
class LocalizationResult:
    """Outcome for one query. ``R`` [3,3], ``t`` [3] world-to-camera, None if not localized."""

    name: str
    localized: bool
    R: Optional[np.ndarray]
    t: Optional[np.ndarray]
    num_inliers: int
    timing: dict
    diagnostics: dict = field(default_factory=dict)
    reason: str = ""

    @property
    def qvec(self) -> np.ndarray:
        return rotmat_to_quat(self.R)

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.R, self.t)

    def pose_line(self) -> str:
        """``name qw qx qy qz tx ty tz`` (hloc's format)."""
        q, t = self.qvec, self.t
        return f"{self.name} " + " ".join(f"{v:.10g}" for v in (*q, *t))


class _Timer:
    def __init__(self, device: torch.device):
        self.t = {k: 0.0 for k in STAGES}
        self.sync = device.type == "cuda"

    def add(self, key: str, t0: float) -> float:
        if self.sync:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.t[key] += now - t0
        return now


class Localizer:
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
            side = gmap.meta.get("training", {}).get("max_side") or self.config.max_side
            self.config = dataclasses.replace(self.config, warp_max_side=int(side))
        self.extractor = get_extractor(self.device)
        ext = gmap.meta.get("training", {}).get("extent")
        self.extent = float(ext) if ext else float((self.map.means - self.map.means.mean(0)).norm(dim=1).median())
        self._set_coarse_targets()

    def _set_coarse_targets(self) -> None:
        """Descriptors [M,D] (unit) and world points [M,3] that Coarse matches against."""
        lm, which = self.map.landmarks, self.config.coarse_targets
        if which == "landmarks" and (lm is None or len(lm) == 0):
            raise GsplatlocError("this map has no landmarks (rebuild it with gsplatloc build-map, or use "
                                 "coarse_targets='gaussians')")
        self._coarse_pnp = self.config.pnp
        if which != "gaussians" and lm is not None and len(lm) > 0:
            self.coarse_targets = "landmarks"
            if self.config.landmark_reproj_error is not None:
                self._coarse_pnp = dataclasses.replace(self.config.pnp,
                                                       max_reproj_error=self.config.landmark_reproj_error)
            self._match_feats = lm.desc.to(self.device).float()
            self._match_xyz = lm.xyz.detach().cpu().double().numpy()
            return
        self.coarse_targets = "gaussians"
        keep = self.map.opacities >= self.config.min_opacity
        keep &= self.map.features.norm(dim=1) > 1e-8
        idx = keep.nonzero()[:, 0]
        self._match_feats = normalize_features(self.map.features[idx])
        self._match_xyz = self.map.means[idx].detach().cpu().double().numpy()

    # ------------------------------------------------------------------ helpers
    def _render(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int, features: bool):
        vm = torch.eye(4, device=self.device)
        vm[:3, :3] = torch.tensor(np.asarray(R), dtype=torch.float32)
        vm[:3, 3] = torch.tensor(np.asarray(t), dtype=torch.float32)
        with torch.no_grad():
            return self.map.render(vm, torch.as_tensor(K, dtype=torch.float32, device=self.device), width, height,
                                   features=features, backend=self.config.backend)

    @staticmethod
    def _prepare(image: np.ndarray, K: np.ndarray, max_side: Optional[int]) -> tuple[np.ndarray, np.ndarray, float]:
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
            w2, h2 = max(MIN_QUERY_SIDE, round(W * s)), max(MIN_QUERY_SIDE, round(H * s))
            image = cv2.resize(image, (w2, h2), interpolation=cv2.INTER_AREA)
            K = resize_intrinsics(K, W, H, w2, h2)
        return image, K, s

    def _fail(self, name: str, reason: str, timer: _Timer, t_start: float, diag: dict, n_inl: int = 0):
        timer.add("total", t_start)
        diag["reason"] = reason
        return LocalizationResult(name, False, None, None, n_inl, timer.t, diag, reason)

    # ------------------------------------------------------------------ stages
    def correspondences(self, kp) -> tuple[np.ndarray, np.ndarray]:
        """Coarse's 2D-3D matches: query keypoints [M,2] (pixels) and the world points
        [M,3] of the landmarks or Gaussians their descriptors match."""
        cfg = self.config
        m = match_descriptors(kp.descriptors, self._match_feats, cfg.min_similarity, cfg.ratio, cfg.mutual)
        return kp.keypoints[m.query_idx].cpu().double().numpy(), self._match_xyz[m.target_idx.cpu().numpy()]

    def coarse(self, kp, K: np.ndarray, width: int, height: int, timer: _Timer, diag: dict,
               image: Optional[np.ndarray] = None) -> tuple[PnPResult, Optional[float]]:
        """Match keypoints to Gaussians, PnP-RANSAC; returns (result, verification NCC).

        With verification on and a low inlier ratio, up to ``coarse_hypotheses`` poses
        are found (each PnP on the matches the previous ones left out) and the one whose
        render agrees best with the query (NCC) wins: symmetric scenes (a box on a plain
        floor) otherwise give confident poses from the wrong side.
        """
        t0 = time.perf_counter()
        cfg = self.config
        p2, p3 = self.correspondences(kp)
        t0 = timer.add("matching", t0)
        diag["num_matches"] = len(p2)
        pnp_cfg = self._coarse_pnp
        res = solve_pnp(p2, p3, K, width, height, pnp_cfg)
        if not res.success and pnp_cfg is not cfg.pnp:
            # a weak map's landmarks may be too imprecise for the tight threshold: the loose one
            pnp_cfg = cfg.pnp
            res = solve_pnp(p2, p3, K, width, height, pnp_cfg)
            diag["coarse_loose_threshold"] = True
        if res.success and pnp_cfg is not cfg.pnp and cfg.landmark_noise_threshold is not None:
            diag["coarse_noise_px"] = reprojection_sigma(res, p2, p3, K) / pixel_scale(pnp_cfg, width, height)
            thr = min(cfg.landmark_noise_threshold * diag["coarse_noise_px"], cfg.pnp.max_reproj_error)
            if thr > pnp_cfg.max_reproj_error:  # noisier keypoints than the tight threshold admits
                wide = dataclasses.replace(pnp_cfg, max_reproj_error=thr)
                r2 = solve_pnp(p2, p3, K, width, height, wide)
                if r2.success:
                    res, pnp_cfg = r2, wide
                    diag["coarse_reproj_error"] = thr
        timer.add("pnp", t0)
        ncc = None
        verify = image is not None and cfg.verify_ncc is not None
        if res.success and verify:
            ncc = self.verify(image, res.R, res.t, K, timer)
            hyps = [(ncc, res)]
            alive = ~res.inliers
            while len(hyps) < cfg.coarse_hypotheses and res.inlier_ratio < cfg.hypotheses_below_ratio:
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
            ncc, res = max(hyps, key=lambda h: h[0])
        diag["num_inliers"] = res.num_inliers
        diag["inlier_ratio"] = res.inlier_ratio
        return res, ncc

    def verify(self, image: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, timer: _Timer) -> float:
        """Zero-mean NCC between the grey query and a grey render at (R, t) (low resolution)."""
        import cv2

        t0 = time.perf_counter()
        H, W = image.shape[:2]
        s = self.config.verify_scale
        w, h = max(MIN_RENDER_SIDE, round(W * s)), max(MIN_RENDER_SIDE, round(H * s))
        out = self._render(R, t, resize_intrinsics(K, W, H, w, h), w, h, features=False)
        timer.add("render", t0)
        q = torch.from_numpy(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)).float().mean(-1) / 255.0
        r = out.rgb.clamp(0, 1).mean(-1).cpu()
        # only where the render covers the view AND the query has content: a blank part of
        # the query (a grey-filled partial decode, a lens cap) must not take part at all
        valid = (out.alpha.cpu() > 0.5) & query_content_mask(q)
        if int(valid.sum()) < MIN_VALID_PIXELS:
            return -1.0
        a = q[valid] - q[valid].mean()
        b = r[valid] - r[valid].mean()
        return float((a * b).sum() / ((a * a).sum() * (b * b).sum()).clamp_min(1e-12).sqrt())

    @property
    def fine_matching(self) -> str:
        """What Fine matches against with this map: "landmarks" or "features"."""
        m = self.config.fine_matching
        if m == "auto":
            lm = self.map.landmarks
            return "landmarks" if lm is not None and len(lm) > 0 else "features"
        return m

    def fine(self, kp, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
             timer: _Timer, diag: dict, image: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Fine: iterate render -> match -> PnP from (R, t); returns (R, t, inliers).

        ``kp`` are the query's Fine keypoints (``fine_top_k``). Matching is against the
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
        """World points [M,3] (float64) and unit descriptors [M,D] (CPU) of the landmarks
        Fine matches (``fine_landmark_set``; all of them when too few are triangulated)."""
        lm = self.map.landmarks
        keep = lm.precise().cpu() if self.config.fine_landmark_set == "triangulated" else torch.ones(len(lm), dtype=torch.bool)
        if int(keep.sum()) < self.config.pnp.min_inliers:
            keep = torch.ones(len(lm), dtype=torch.bool)
        return lm.xyz.detach().cpu()[keep].double().numpy(), lm.desc.detach().cpu()[keep].float()

    def fine_landmarks(self, kp, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                       timer: _Timer, diag: dict, image: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Render-and-match against the landmarks: at the current pose render depth,
        project the landmarks not hidden behind it, match every keypoint against those
        within ``fine_radius_px`` (:func:`guided.guided_matches`), PnP-RANSAC with a tight
        threshold; repeat with the next radius until the pose stops moving.

        A step is accepted inside the trust region; with ``image``, the final pose must
        not score lower than the start in the photometric verification."""
        from .guided import guided_matches, project_points

        cfg = self.config
        lm_xyz, lm_desc = self._fine_targets
        scale = max(width, height) / REFERENCE_SIDE_PX
        w4, h4 = max(MIN_RENDER_SIDE, round(width * cfg.verify_scale)), max(MIN_RENDER_SIDE, round(height * cfg.verify_scale))
        K4 = resize_intrinsics(K, width, height, w4, h4)
        pnp_cfg = dataclasses.replace(cfg.pnp, max_reproj_error=cfg.fine_landmark_reproj_error)
        kp_uv = kp.keypoints.detach().cpu().double().numpy()
        kp_desc = kp.descriptors.detach().cpu().float()
        R0, t0_, n_inl = R, t, diag.get("num_inliers", 0)
        its, geo, steps, reused = 0, None, [], 0
        depth, rendered_at = None, None
        for i in range(cfg.fine_iterations):
            t0 = time.perf_counter()
            if depth is None or _shift_px(rendered_at, (R, t), K4, depth) >= cfg.fine_depth_reuse_px:
                out = self._render(R, t, K4, w4, h4, features=False)
                depth = torch.where(out.alpha > 0.5, out.depth, torch.zeros_like(out.depth)).cpu().numpy()
                rendered_at = (R, t)
            else:
                reused += 1
            t0 = timer.add("render", t0)
            vis, uv = project_points(lm_xyz, R, t, K, width, height, depth, K4)
            radius = cfg.fine_radius_px[min(i, len(cfg.fine_radius_px) - 1)] * scale
            qi, li, _ = guided_matches(kp_uv, kp_desc, uv, lm_desc[torch.from_numpy(vis)], radius,
                                       min_similarity=cfg.fine_landmark_similarity, ratio=cfg.fine_landmark_ratio)
            p2, p3 = kp_uv[qi], lm_xyz[vis[li]]
            t0 = timer.add("matching", t0)
            res = solve_pnp(p2, p3, K, width, height, pnp_cfg)
            timer.add("pnp", t0)
            its += 1
            steps.append((len(vis), len(p2), res.num_inliers))
            if not res.success:
                diag["fine_rejected"] = res.reason
                break
            dt = np.linalg.norm(camera_center(res.R, res.t) - camera_center(R, t))
            dr = rotation_angle_deg(res.R, R)
            if dt > cfg.fine_max_move * self.extent or dr > cfg.fine_max_rotation_deg:
                diag["fine_rejected"] = f"moved {dt:.3g} units / {dr:.2f} deg"
                break
            R, t, n_inl = res.R, res.t, res.num_inliers
            geo = (p3[res.inliers], p2[res.inliers])
            if i + 1 >= len(cfg.fine_radius_px) and dt < cfg.fine_stop_translation * self.extent \
                    and dr < cfg.fine_stop_rotation_deg:
                break
        if image is not None and cfg.verify_ncc is not None and geo is not None:
            ncc0 = diag.get("verify_ncc")
            if ncc0 is None:
                ncc0 = self.verify(image, R0, t0_, K, timer)
            ncc = self.verify(image, R, t, K, timer)
            if ncc < ncc0 - NCC_DROP_TOLERANCE:
                diag["fine_rejected"] = f"verification dropped {ncc0:.3f} -> {ncc:.3f}"
                R, t, n_inl, geo = R0, t0_, diag.get("num_inliers", 0), None
        diag["fine_iterations"] = its
        diag["fine_depth_reused"] = reused  # iterations that took the previous occlusion depth
        diag["fine_steps"] = steps  # (landmarks visible, guided matches, PnP inliers) per iteration
        diag["fine_inliers"] = n_inl
        diag["fine_matches"] = geo
        return R, t, n_inl

    def fine_features(self, kp, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                      timer: _Timer, diag: dict, image: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Feature-based refinement: render features + depth, match, back-project, PnP.

        A PnP result is accepted only inside a trust region around the current pose and,
        with ``image``, if the photometric verification score does not drop."""
        cfg = self.config
        s = cfg.fine_scale
        w2, h2 = max(MIN_RENDER_SIDE, round(width * s)), max(MIN_RENDER_SIDE, round(height * s))
        Ks = resize_intrinsics(K, width, height, w2, h2)
        pnp_cfg = dataclasses.replace(cfg.pnp, max_reproj_error=cfg.fine_reproj_error)
        n_inl = diag.get("num_inliers", 0)
        its = 0
        geo = None
        verify = image is not None and cfg.verify_ncc is not None
        ncc_now = diag.get("verify_ncc")  # Coarse's score; computed here after a prior
        if verify and ncc_now is None:
            ncc_now = self.verify(image, R, t, K, timer)
        for _ in range(cfg.fine_iterations):
            t0 = time.perf_counter()
            out = self._render(R, t, Ks, w2, h2, features=True)
            t0 = timer.add("render", t0)
            valid = ((out.alpha > cfg.fine_min_alpha) & (out.depth > 0)).reshape(-1)
            idx = valid.nonzero()[:, 0]
            if idx.numel() < MIN_VALID_PIXELS:
                break
            fmap = F.normalize(out.features.reshape(-1, out.features.shape[-1])[idx], dim=-1)
            m = match_descriptors(kp.descriptors, fmap, cfg.min_similarity, cfg.ratio, cfg.mutual)
            pix = idx[m.target_idx]
            u = (pix % w2).double() + 0.5
            v = torch.div(pix, w2, rounding_mode="floor").double() + 0.5
            z = out.depth.reshape(-1)[pix].double()
            Xc = torch.stack([(u - Ks[0, 2]) / Ks[0, 0] * z, (v - Ks[1, 2]) / Ks[1, 1] * z, z], -1).cpu().numpy()
            Xw = (Xc - t) @ R  # R^T (Xc - t)
            p2 = kp.keypoints[m.query_idx].cpu().double().numpy()
            t0 = timer.add("matching", t0)
            res = solve_pnp(p2, Xw, K, width, height, pnp_cfg)
            timer.add("pnp", t0)
            its += 1
            if not res.success:
                break
            dt = np.linalg.norm(camera_center(res.R, res.t) - camera_center(R, t))
            dr = rotation_angle_deg(res.R, R)
            if dt > cfg.fine_max_move * self.extent or dr > cfg.fine_max_rotation_deg:
                diag["fine_rejected"] = f"moved {dt:.3g} units / {dr:.2f} deg"
                break
            if verify:
                ncc = self.verify(image, res.R, res.t, K, timer)
                if ncc < ncc_now - NCC_DROP_TOLERANCE:
                    diag["fine_rejected"] = f"verification dropped {ncc_now:.3f} -> {ncc:.3f}"
                    break
                ncc_now = ncc
            R, t, n_inl = res.R, res.t, res.num_inliers
            geo = (Xw[res.inliers], p2[res.inliers])
            if dt < cfg.fine_stop_translation * self.extent and dr < cfg.fine_stop_rotation_deg:
                break
        diag["fine_iterations"] = its
        diag["fine_inliers"] = n_inl
        diag["fine_matches"] = geo  # (world points [M,3], query pixels [M,2]) of the last PnP's inliers
        return R, t, n_inl

    def _at_warp_side(self, query: torch.Tensor, K: np.ndarray, width: int, height: int):
        """The query [H,W,3] and K resized (area) to ``warp_max_side`` when larger:
        (query, K, width, height)."""
        side = self.config.warp_max_side
        if not side or max(width, height) <= side:
            return query, K, width, height
        s = side / max(width, height)
        w2, h2 = max(MIN_QUERY_SIDE, round(width * s)), max(MIN_QUERY_SIDE, round(height * s))
        query = F.interpolate(query.permute(2, 0, 1)[None], (h2, w2), mode="area")[0].permute(1, 2, 0)
        return query, resize_intrinsics(K, width, height, w2, h2), w2, h2

    def warp_reference(self, query: torch.Tensor, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                       height: int, timer: _Timer):
        """The query [H,W,3] and K at ``warp_max_side`` and the map's render there at (R, t):
        (query, K, width, height, RenderOutput), what :meth:`warp` and
        :meth:`aligned_psnr` compare."""
        t0 = time.perf_counter()
        query, K, w2, h2 = self._at_warp_side(query, K, width, height)
        out = self._render(R, t, K, w2, h2, features=False)
        timer.add("render", t0)
        return query, K, w2, h2, out

    def warp(self, query: torch.Tensor, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
             timer: _Timer, diag: dict, record: bool = False, geo=None, reference=None):
        """Photometric refinement at ``warp_max_side``; query [H,W,3] float in [0,1].

        ``geo``: optional (world points [M,3], pixels [M,2] at width x height) added as a
        robust reprojection term (Fine's inlier matches). ``reference``: this pose's
        :meth:`warp_reference` when already rendered."""
        w0, h0 = width, height
        query, K, width, height, out = reference or self.warp_reference(query, R, t, K, width, height, timer)
        if geo is not None and (width, height) != (w0, h0):
            geo = (geo[0], geo[1] * np.array([width / w0, height / h0]))
        t0 = time.perf_counter()
        wcfg = dataclasses.replace(self.config.warp, record=record) if record else self.config.warp
        T = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=self.device)  # noqa: E731
        args = (query, out.rgb.clamp(0, 1), out.depth, out.alpha, T(K), T(R), T(t), wcfg)
        res = refine(*args)
        if geo is not None and len(geo[0]) >= 6:
            # the joint photometric + reprojection optimum replaces the photometric one only
            # if the images still agree there: Fine's matches pull a pose off when the map's
            # rendered features are poor (short training), and then photometry must win
            res_g = refine(*args, geo=geo)
            ratio = res_g.photometric / max(res.photometric, 1e-12)
            diag["warp_geo_photometric_ratio"] = ratio
            if ratio <= 1.0 + self.config.geo_tolerance:
                res = res_g
                diag["warp_geometric"] = True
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
                     timer: _Timer, reference=None) -> float:
        """PSNR (dB) of the render at (R, t) against the query [H,W,3] in [0,1], at the
        warp's resolution, over the pixels the map covers (alpha >= the warp's
        min_alpha), after a per-channel gain and bias fit (exposure): how well the map's
        photometry explains this query once aligned. No ground truth involved.
        ``reference``: this pose's :meth:`warp_reference` when already rendered."""
        query, K, width, height, out = reference or self.warp_reference(query, R, t, K, width, height, timer)
        ok = out.alpha >= self.config.warp.min_alpha
        if int(ok.sum()) < MIN_VALID_PIXELS:
            return float("-inf")
        mse = aligned_mse(out.rgb.clamp(0, 1)[ok], query.to(out.rgb.device)[ok])
        return -10.0 * float(np.log10(max(mse, 1e-12)))

    def sharpness_ratio(self, query: torch.Tensor, reference) -> float:
        """How much sharper the query [H,W,3] in [0,1] is than the map's render of it
        (``reference``: a :meth:`warp_reference`), by :func:`gsplatloc.localize.warp.sharpness_ratio`
        on the pixels the map covers (alpha >= the warp's min_alpha). Sensor noise and
        detail the map lacks raise it; alignment barely moves it (no ground truth
        involved). nan when the map covers too few pixels."""
        query, _, _, _, out = reference
        return sharpness_ratio(query.to(out.rgb.device), out.rgb.clamp(0, 1), out.alpha,
                               self.config.warp.min_alpha, MIN_VALID_PIXELS)

    # ------------------------------------------------------------------ entry points
    def localize(self, image: np.ndarray, K: np.ndarray, variant: str = "base",
                 prior: Optional[tuple[np.ndarray, np.ndarray]] = None, name: str = "query",
                 record: bool = False) -> LocalizationResult:
        """Localize an RGB uint8 image [H,W,3] with intrinsics K [3,3] (COLMAP convention).

        Returns a :class:`LocalizationResult`; ``localized=False`` (with ``reason``) when
        the query has too few features or PnP inliers -- never a made-up pose.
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
        timer = _Timer(self.device)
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

    def _keypoints(self, q: "_Query", timer: _Timer, diag: dict) -> None:
        """The query's keypoints: ``top_k`` for Coarse (``q.kp``) and, with ``q.fine``, the
        ``fine_top_k`` strongest for Fine (``q.kp_fine``; XFeat ranks by score, so
        Coarse's are its first ``top_k``): one extraction."""
        t0 = time.perf_counter()
        cfg = self.config
        n = max(cfg.top_k, cfg.fine_top_k) if q.fine and self.fine_matching == "landmarks" else cfg.top_k
        kp = self.extractor.keypoints(q.tensor, n)
        q.kp_fine = kp
        q.kp = kp if len(kp) <= cfg.top_k else Keypoints(kp.keypoints[:cfg.top_k], kp.scores[:cfg.top_k],
                                                          kp.descriptors[:cfg.top_k])
        timer.add("features", t0)
        diag["num_keypoints"] = len(q.kp)

    def _coarse_stage(self, q: "_Query", timer: _Timer, diag: dict):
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

    def _roll_search(self, q: "_Query", timer: _Timer, diag: dict):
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

    def _variant(self, v: str, q: "_Query", R, t, n, shared: dict, shared_elapsed: float, d: dict, name: str,
                 record: bool) -> LocalizationResult:
        """One variant from the shared coarse pose (R, t) in the (possibly turned) query's frame."""
        tv = _Timer(self.device)
        tv.t = dict(shared)
        t_v = time.perf_counter()
        H, W = q.image.shape[:2]
        R_start, t_start = R, t
        if v == "fine" and q.kp is not None and len(q.kp) >= self.config.pnp.min_inliers:
            R, t, n = self.fine(q.kp_fine, R, t, q.K, W, H, tv, d, image=q.image)
            d["fine_pose"] = q.unroll(R, t)
        warp = self.config.fine_warp if d.get("fine_matching") == "landmarks" else "on"
        query = q.tensor.permute(1, 2, 0)
        if v == "base" or (v == "fine" and warp != "off"):
            cfg = self.config
            geo = d.get("fine_matches") if v == "fine" and cfg.fine_geometric else None
            # (when Fine's matching found no pose, the warp's is the only refinement)
            gate = v == "fine" and warp == "auto" and d.get("fine_matches") is not None
            ref = self.warp_reference(query, R, t, q.K, W, H, tv)
            skip = False
            if gate and cfg.fine_warp_max_sharpness is not None:
                d["warp_sharpness_ratio"] = self.sharpness_ratio(query, ref)
                if d["warp_sharpness_ratio"] <= cfg.fine_warp_max_sharpness:
                    gate = False  # the map renders what the camera sees: warp, as Base
            if gate and cfg.fine_warp_skip_margin is not None:
                d["warp_psnr_before"] = self.aligned_psnr(query, R, t, q.K, W, H, tv, reference=ref)
                skip = d["warp_psnr_before"] < cfg.fine_warp_min_psnr - cfg.fine_warp_skip_margin
            if skip:
                d["fine_warp_kept"] = False
                d["fine_warp_skipped"] = True
            else:
                Rf, tf = R, t
                R, t = self.warp(query, R, t, q.K, W, H, tv, d, record=record, geo=geo, reference=ref)
                if gate:
                    d["warp_psnr"] = self.aligned_psnr(query, R, t, q.K, W, H, tv)
                    d["fine_warp_kept"] = d["warp_psnr"] >= cfg.fine_warp_min_psnr
                    if not d["fine_warp_kept"]:
                        R, t = Rf, tf
        if v == "fine" and self.config.fine_mean_with_base and d.get("fine_matches") is not None:
            Rb, tb = self.warp(query, R_start, t_start, q.K, W, H, tv, {})
            d["fine_base_pose"] = q.unroll(Rb, tb)
            poses = [(R, t), (Rb, tb)]
            agree = self.config.fine_mean_with_coarse
            if agree is not None and d.get("fine_warp_kept") is False:  # the photometry is not trusted
                C_own, C_base = camera_center(R, t), camera_center(Rb, tb)
                off = float(np.linalg.norm(camera_center(R_start, t_start) - 0.5 * (C_own + C_base)))
                d["fine_coarse_offset"] = off / max(float(np.linalg.norm(C_own - C_base)), 1e-12)
                if d["fine_coarse_offset"] <= agree:
                    poses.append((R_start, t_start))
            d["fine_mean_of"] = len(poses)
            R, t = _mean_pose(*poses)
        tv.t["total"] = shared_elapsed + (time.perf_counter() - t_v)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            return LocalizationResult(name, False, None, None, n, tv.t, d, "non-finite pose")
        R, t = q.unroll(R, t)
        return LocalizationResult(name, True, R, t, n, tv.t, d)


def _mean_pose(*poses: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Mean of world-to-camera poses (R [3,3], t [3]): the centres' mean and the
    rotations' chordal mean (the rotation nearest the mean of the matrices)."""
    R = orthonormalize(sum(np.asarray(p[0], np.float64) for p in poses) / len(poses))
    C = sum(camera_center(*p) for p in poses) / len(poses)
    return R, -R @ C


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
