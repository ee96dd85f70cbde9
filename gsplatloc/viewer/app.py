"""The viser viewer: splats, cameras, estimates, the query panel and the live hook
(docs/viewer.md). Imported lazily (viser is an optional extra)."""
from __future__ import annotations

import math
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import cv2
import numpy as np
import torch

from ..errors import GsplatlocError
from ..geometry import camera_center, rotmat_to_quat
from . import require_viser
from .poses import error_color, read_poses_file, read_report, read_unlocalized, split_poses_arg, unlocalized_path
from .splats import DEFAULT_MAX_SPLATS, splat_arrays

MAPPING_COLOR = (150, 150, 150)
GT_COLOR = (40, 90, 255)
FAILED_COLOR = (230, 20, 20)
VARIANT_COLORS = {"coarse": (255, 140, 0), "base": (220, 0, 220), "fine": (0, 190, 190), "live": (255, 200, 0)}
_EXTRA_COLORS = [(120, 60, 200), (0, 140, 70), (200, 100, 60), (60, 60, 60)]
NONE = "(none)"


@dataclass
class Query:
    """A query the viewer knows: ground truth (``R``, ``t``; None for a live query not in
    the scene), intrinsics (``K``, ``width``, ``height``) and where its image comes from."""

    name: str
    key: str
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    K: Optional[np.ndarray] = None
    width: int = 0
    height: int = 0
    frame: Any = None
    image: Optional[np.ndarray] = None


@dataclass
class Estimate:
    """One variant's outcome for one query (world-to-camera ``R``, ``t``; None when not
    localized) and its numbers; errors in cm (scene units x 100) and degrees."""

    name: str
    variant: str
    localized: bool
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    translation_cm: float = math.nan
    rotation_deg: float = math.nan
    num_inliers: Optional[int] = None
    time_s: Optional[float] = None
    reason: str = ""
    extra: dict = field(default_factory=dict)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "_"


def _c2w_wxyz(R: np.ndarray) -> np.ndarray:
    return rotmat_to_quat(np.asarray(R, dtype=np.float64).T)


def _fit(img: np.ndarray, side: int) -> np.ndarray:
    """Resized so the longer side is ``side`` (downscaled with INTER_AREA)."""
    h, w = img.shape[:2]
    s = side / max(h, w)
    if abs(s - 1) < 1e-6:
        return img
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)


class Viewer:
    """A viser server showing a map, a scene's cameras and localization results.

    ``map``: a :class:`~gsplatloc.mapping.GaussianMap` or a map folder. ``scene``: a
    :class:`~gsplatloc.data.Scene` or a scene folder (mapping cameras, query ground
    truth and images). ``poses``: estimates from poses files, as a path, a list of paths
    or ``VARIANT=PATH`` strings, or a {variant: path} dict. ``report``: a report file
    or dict (docs/report.md) giving the per-query numbers. ``max_splats``: level of
    detail (the most visible Gaussians are kept; None: all). ``max_cameras``: mapping
    frusta shown (evenly subsampled). ``cut``: hide Gaussians above this fraction of the
    map's height (along the scene's up direction; 1: none), to look into a room.

    ``server`` is viser's :class:`viser.ViserServer`; ``close()`` stops it. The scene
    nodes are ``/map/gaussians``, ``/cameras/mapping/<i>``, ``/queries/gt/<key>``,
    ``/estimates/<variant>/<key>`` (frustum), ``/estimates/<variant>/error/<key>`` (line
    to the ground truth) and ``/estimates/<variant>/failed/<key>`` (label);
    ``handles`` maps these names to viser's handles.
    """

    def __init__(self, map, scene=None, poses=None, report=None, host: str = "127.0.0.1", port: int = 8080,
                 *, max_splats: Optional[int] = DEFAULT_MAX_SPLATS, max_cameras: int = 300, thumb_side: int = 128,
                 panel_side: int = 320, cut: float = 1.0, device: str = "cpu", verbose: bool = False):
        viser = require_viser()
        from ..mapping import GaussianMap

        self.map = map if isinstance(map, GaussianMap) else GaussianMap.load(map, device=device)
        if scene is not None and not hasattr(scene, "queries"):
            from ..data import load_scene

            scene = load_scene(scene)
        self.scene = scene
        self.thumb_side, self.panel_side, self.max_cameras = int(thumb_side), int(panel_side), int(max_cameras)
        self.queries: dict[str, Query] = {}
        self.estimates: dict[str, dict[str, Estimate]] = {}
        self.handles: dict[str, Any] = {}
        self.selection: Optional[dict] = None
        self._lock = threading.RLock()
        self._selecting = False
        self._variant_boxes: dict = {}
        self._report = read_report(report) if report is not None else {}
        self._pose_sources = self._pose_sources_of(poses)  # validated before the server starts
        self.splats = splat_arrays(self.map, max_splats)
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        try:
            self._geometry()
            self._add_map(cut)
            self._add_scene_cameras()
            self._build_gui()
            self._load_estimates()
            self._initial_view()
        except BaseException:
            self.server.stop()
            raise

    # ------------------------------------------------------------------ public
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}/"

    def close(self) -> None:
        """Stop the server (idempotent)."""
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            server.stop()

    def __enter__(self) -> "Viewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add_estimate(self, name: str, R: Optional[np.ndarray], t: Optional[np.ndarray], variant: str = "live", *,
                     localized: Optional[bool] = None, K: Optional[np.ndarray] = None,
                     image: Optional[np.ndarray] = None, num_inliers: Optional[int] = None,
                     time_s: Optional[float] = None, reason: str = "", **extra) -> Estimate:
        """Show (or replace) ``variant``'s estimate of query ``name``: world-to-camera
        ``R`` [3,3], ``t`` [3], or None with ``localized=False`` and a ``reason``.

        The live hook: thread-safe, callable from a running service. A ``name`` of the
        scene's queries gets its error against the ground truth; another name is a new
        query, drawn with ``K`` (3x3, pixels; default: the first query's) and ``image``
        (RGB uint8, its thumbnail on the frustum and the panel's query image).
        """
        localized = (R is not None and t is not None) if localized is None else bool(localized)
        if localized and (R is None or t is None):
            raise GsplatlocError(f"add_estimate({name!r}): localized without R and t")
        with self._lock:
            q = self.queries.get(name)
            if q is None:
                q = self._new_query(name, K, image)
            elif image is not None and q.frame is None:
                q.image = np.asarray(image)
            est = Estimate(name, variant, localized,
                           None if not localized else np.asarray(R, dtype=np.float64).reshape(3, 3),
                           None if not localized else np.asarray(t, dtype=np.float64).reshape(3),
                           num_inliers=num_inliers, time_s=time_s, reason=reason or "", extra=dict(extra))
            self._set_errors(est, q)
            self._put(est)
            return est

    def add_result(self, result, variant: str = "live", *, K=None, image=None) -> Estimate:
        """:meth:`add_estimate` from a :class:`~gsplatloc.localize.LocalizationResult`."""
        return self.add_estimate(result.name, result.R, result.t, variant, localized=bool(result.localized), K=K,
                                 image=image, num_inliers=int(result.num_inliers),
                                 time_s=float(result.timing.get("total", 0.0)), reason=result.reason)

    def clear_estimates(self, variant: Optional[str] = None) -> None:
        """Remove one variant's estimates (all with None)."""
        with self._lock:
            for v in [variant] if variant else list(self.estimates):
                for est in list(self.estimates.get(v, {}).values()):
                    self._remove_drawing(est)
                self.estimates.pop(v, None)
            self._recolor_gt()

    def set_feature_colors(self, on: bool) -> None:
        """Colour the Gaussians by descriptor (PCA of the 64-D features) or by RGB."""
        self._feature_box.value = bool(on)  # the checkbox's callback updates the splats

    def select_query(self, name: str, variant: Optional[str] = None) -> dict:
        """Show query ``name`` in the panel (its image, the render at ``variant``'s
        estimate and their difference, and its numbers); returns those numbers."""
        with self._lock:
            if name not in self.queries:
                raise GsplatlocError(f"unknown query {name!r}")
            q = self.queries[name]
            if variant is None:
                cur = self._variant_dd.value
                variant = cur if cur in self.estimates and name in self.estimates[cur] else next(
                    (v for v in self.estimates if name in self.estimates[v]), cur)
            est = self.estimates.get(variant, {}).get(name)
            img = self._query_image(q)
            render = diff = None
            if est is not None and est.localized and q.K is not None:
                render = self._render(est.R, est.t, q, img.shape[1], img.shape[0])
                diff = self._difference(img, render)
            blank = np.full_like(img, 235)
            info = {"name": name, "variant": variant, "localized": None if est is None else est.localized,
                    "translation_cm": None if est is None else est.translation_cm,
                    "rotation_deg": None if est is None else est.rotation_deg,
                    "num_inliers": None if est is None else est.num_inliers,
                    "time_s": None if est is None else est.time_s, "reason": "" if est is None else est.reason,
                    "rendered": render is not None}
            self._selecting = True
            try:
                if variant in self._variant_dd.options:
                    self._variant_dd.value = variant
                self._query_dd.value = name
            finally:
                self._selecting = False
            self._img_query.image = img
            self._img_render.image = render if render is not None else blank
            self._img_diff.image = diff if diff is not None else blank
            self._info.content = self._info_markdown(info)
            self.selection = info
            return info

    # ------------------------------------------------------------------ set-up
    def _pose_sources_of(self, poses) -> list[tuple[str, Path]]:
        if poses is None:
            return []
        if isinstance(poses, Mapping):
            items = [(str(v), Path(p)) for v, p in poses.items()]
        else:
            items = []
            for p in [poses] if isinstance(poses, (str, Path)) else list(poses):
                v, path = split_poses_arg(p) if isinstance(p, str) else (None, Path(p))
                if v is None:  # a report with one variant names it; else the file's stem
                    v = next(iter(self._report)) if len(self._report) == 1 else path.stem
                items.append((v, path))
        for _, p in items:
            if not p.is_file():
                raise GsplatlocError(f"{p}: poses file not found")
        return items

    def _geometry(self) -> None:
        m = self.splats.centers.astype(np.float64)
        lo, hi = np.percentile(m, 2, axis=0), np.percentile(m, 98, axis=0)
        self.center = (lo + hi) / 2
        self.extent = float(max(np.linalg.norm(hi - lo), 1e-6))
        frames = list(self.scene.mapping) + list(self.scene.queries) if self.scene is not None else []
        if frames:  # up: opposite of the cameras' mean y axis (OpenCV: y down)
            up = -np.mean([f.R[1] for f in frames], axis=0)
            self.up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else np.array([0.0, 0.0, 1.0])
            cams = np.array([f.center for f in frames])
            spread = float(np.linalg.norm(cams.max(0) - cams.min(0)))
            self.frustum_scale = float(np.clip(0.04 * max(spread, 0.25 * self.extent), 1e-3 * self.extent,
                                               0.08 * self.extent))
        else:
            self.up = np.array([0.0, 0.0, 1.0])
            self.frustum_scale = 0.04 * self.extent
        self.server.scene.set_up_direction(tuple(float(v) for v in self.up))
        h = self.splats.centers.astype(np.float64) @ self.up
        self._height = h
        self._h_lo, self._h_hi = float(np.percentile(h, 0.5)), float(np.percentile(h, 99.5))

    def _add_map(self, cut: float) -> None:
        self._cut = float(cut)
        s = self.splats
        mask = self._cut_mask()
        self.handles["/map/gaussians"] = self.server.scene.add_gaussian_splats(
            "/map/gaussians", centers=s.centers[mask], covariances=s.covariances[mask], rgbs=s.rgbs[mask],
            opacities=s.opacities[mask])
        self._feature_colors = False

    def _cut_mask(self) -> np.ndarray:
        if self._cut >= 1.0:
            return np.ones(len(self.splats), bool)
        return self._height <= self._h_lo + self._cut * (self._h_hi - self._h_lo)

    def _update_splats(self) -> None:
        s, mask = self.splats, self._cut_mask()
        rgbs = s.feature_rgbs if self._feature_colors else s.rgbs
        self.handles["/map/gaussians"].set_gaussians(s.centers[mask], s.covariances[mask], rgbs[mask],
                                                     s.opacities[mask])
        self._splat_md.content = self._splat_text()

    def _splat_text(self) -> str:
        shown = int(self._cut_mask().sum())
        return (f"**{shown:,}** of {self.splats.num_total:,} Gaussians shown "
                f"({len(self.splats):,} after level of detail)")

    def _frustum(self, name: str, R, t, K, width: int, height: int, color, image=None, scale: float = 1.0):
        fy = float(K[1, 1])
        h = self.server.scene.add_camera_frustum(
            name, fov=2 * math.atan2(height / 2, fy), aspect=width / height, scale=self.frustum_scale * scale,
            thickness=1.5, thickness_units="screen", color=color, image=image,
            wxyz=_c2w_wxyz(R), position=camera_center(R, t))
        self.handles[name] = h
        return h

    def _add_scene_cameras(self) -> None:
        sc = self.server.scene
        self.handles["/cameras/mapping"] = sc.add_frame("/cameras/mapping", show_axes=False)
        self.handles["/queries/gt"] = sc.add_frame("/queries/gt", show_axes=False)
        self.handles["/estimates"] = sc.add_frame("/estimates", show_axes=False)
        if self.scene is None:
            return
        mapping = list(self.scene.mapping)
        if len(mapping) > self.max_cameras:
            mapping = [mapping[i] for i in np.linspace(0, len(mapping) - 1, self.max_cameras).round().astype(int)]
        for i, f in enumerate(mapping):
            self._frustum(f"/cameras/mapping/{i:05d}", f.R, f.t, f.K, f.camera.width, f.camera.height, MAPPING_COLOR,
                          image=self._thumb(f), scale=0.8)
        for f in self.scene.queries:
            q = Query(f.name, f"{len(self.queries):05d}_{_safe(f.name)}", f.R, f.t, f.K, f.camera.width,
                      f.camera.height, frame=f)
            self.queries[f.name] = q
            self._draw_gt(q)

    def _thumb(self, frame_or_image) -> Optional[np.ndarray]:
        try:
            img = frame_or_image.load_image() if hasattr(frame_or_image, "load_image") else frame_or_image
        except GsplatlocError:
            return None  # an unreadable image: a frustum without a picture
        return None if img is None else _fit(np.asarray(img)[..., :3], self.thumb_side)

    def _draw_gt(self, q: Query) -> None:
        name = f"/queries/gt/{q.key}"
        h = self._frustum(name, q.R, q.t, q.K, q.width, q.height, GT_COLOR,
                          image=self._thumb(q.frame if q.frame is not None else q.image))
        h.on_click(lambda _e, n=q.name: self.select_query(n))

    def _new_query(self, name: str, K, image) -> Query:
        if K is None:
            ref = next(iter(self.queries.values()), None)
            if ref is not None and ref.K is not None:
                K, w, hgt = ref.K, ref.width, ref.height
            elif image is not None:
                hgt, w = np.asarray(image).shape[:2]
                f = 0.8 * max(w, hgt)  # a plausible focal: ~64 deg horizontal field of view
                K = np.array([[f, 0, w / 2], [0, f, hgt / 2], [0, 0, 1.0]])
            else:
                K, w, hgt = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]]), 640, 480
        else:
            K = np.asarray(K, dtype=np.float64)
            if image is not None:
                hgt, w = np.asarray(image).shape[:2]
            else:
                w, hgt = int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))
        q = Query(name, f"{len(self.queries):05d}_{_safe(name)}", None, None, np.asarray(K, np.float64), int(w),
                  int(hgt), image=None if image is None else np.asarray(image))
        self.queries[name] = q
        self._query_dd.options = [NONE] + list(self.queries)
        return q

    # ------------------------------------------------------------------ estimates
    def _load_estimates(self) -> None:
        names = [f.name for f in self.scene.queries] if self.scene is not None else []
        sourced = set()
        for variant, path in self._pose_sources:
            poses = read_poses_file(path)
            failed = read_unlocalized(unlocalized_path(path))
            numbers = self._report.get(variant, {})
            for name in dict.fromkeys(names + list(poses)):
                num = numbers.get(name, {})
                if name in poses:
                    R, t = poses[name]
                    self._add_from_file(name, variant, R, t, True, num, "")
                else:
                    reason = failed.get(name) or num.get("reason") or f"not in {path.name}"
                    self._add_from_file(name, variant, None, None, False, num, reason)
            sourced.add(variant)
        # report variants without a poses file: numbers and failures (the report holds no poses)
        for variant, numbers in self._report.items():
            if variant in sourced:
                continue
            for name, num in numbers.items():
                loc = bool(num.get("localized", False))
                self._add_from_file(name, variant, None, None, loc, num, num.get("reason", ""))

    def _add_from_file(self, name, variant, R, t, localized, num: dict, reason: str) -> None:
        with self._lock:
            q = self.queries.get(name) or self._new_query(name, None, None)
            est = Estimate(name, variant, localized, R, t, num_inliers=num.get("num_inliers"),
                           time_s=num.get("time_s"), reason=reason)
            self._set_errors(est, q)
            if R is None and "translation_cm" in num:  # numbers only (report without poses)
                est.translation_cm, est.rotation_deg = float(num["translation_cm"]), float(num["rotation_deg"])
            self._put(est)

    def _set_errors(self, est: Estimate, q: Query) -> None:
        from ..evaluation.metrics import pose_error

        if q.R is None:
            return
        if not est.localized:
            est.translation_cm = est.rotation_deg = math.inf
            return
        dt, dr = pose_error(est.R, est.t, q.R, q.t)
        est.translation_cm, est.rotation_deg = 100.0 * dt, dr

    def _variant_node(self, variant: str) -> None:
        if variant in self._variant_boxes:
            return
        node = f"/estimates/{_safe(variant)}"
        self.handles[node] = self.server.scene.add_frame(node, show_axes=False)
        with self._est_folder:
            box = self.server.gui.add_checkbox(f"{variant}", initial_value=True, hint=f"show the {variant} estimates")
        box.on_update(lambda _e, n=node, b=box: setattr(self.handles[n], "visible", b.value))
        self._variant_boxes[variant] = box
        self._variant_dd.options = list(self._variant_boxes)

    def _put(self, est: Estimate) -> None:
        self._variant_node(est.variant)
        old = self.estimates.setdefault(est.variant, {}).get(est.name)
        if old is not None:
            self._remove_drawing(old)
        self.estimates[est.variant][est.name] = est
        q = self.queries[est.name]
        base = f"/estimates/{_safe(est.variant)}"
        color = VARIANT_COLORS.get(est.variant) or _EXTRA_COLORS[len(self.estimates) % len(_EXTRA_COLORS)]
        if est.localized and est.R is not None:
            # a query without ground truth shows its image on the estimate's frustum
            thumb = self._thumb(q.image) if q.R is None and q.image is not None else None
            h = self._frustum(f"{base}/{q.key}", est.R, est.t, q.K, q.width, q.height, color, image=thumb)
            h.on_click(lambda _e, n=est.name, v=est.variant: self.select_query(n, v))
            if q.R is not None:
                seg = np.stack([camera_center(est.R, est.t), camera_center(q.R, q.t)])[None].astype(np.float32)
                col = np.array(error_color(est.translation_cm, est.rotation_deg), np.uint8)
                name = f"{base}/error/{q.key}"
                self.handles[name] = self.server.scene.add_line_segments(
                    name, seg, np.broadcast_to(col, (1, 2, 3)).copy(), thickness=3.0, thickness_units="screen")
        elif not est.localized and q.R is not None:
            name = f"{base}/failed/{q.key}"
            self.handles[name] = self.server.scene.add_label(
                name, f"{est.name}: not localized ({est.variant})", position=camera_center(q.R, q.t),
                font_screen_scale=0.8)
        self._recolor_gt(q)

    def _remove_drawing(self, est: Estimate) -> None:
        key = self.queries[est.name].key
        base = f"/estimates/{_safe(est.variant)}"
        for name in (f"{base}/{key}", f"{base}/error/{key}", f"{base}/failed/{key}"):
            h = self.handles.pop(name, None)
            if h is not None:
                h.remove()

    def _recolor_gt(self, q: Optional[Query] = None) -> None:
        """A ground-truth frustum is red when no variant localized its query."""
        for q in [q] if q is not None else self.queries.values():
            h = self.handles.get(f"/queries/gt/{q.key}")
            if h is None:
                continue
            ests = [v[q.name] for v in self.estimates.values() if q.name in v]
            failed = bool(ests) and not any(e.localized for e in ests)
            h.color = FAILED_COLOR if failed else GT_COLOR

    # ------------------------------------------------------------------ panel
    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Map", order=0):
            self._splat_md = gui.add_markdown(self._splat_text())
            self._feature_box = gui.add_checkbox("Colour by descriptor (PCA)", initial_value=False,
                                                 hint="the first 3 principal components of the 64-D features as RGB")
            self._cut_slider = gui.add_slider("Cut above height", min=0.0, max=1.0, step=0.01,
                                              initial_value=min(self._cut, 1.0),
                                              hint="hide Gaussians above this fraction of the map's height")
            cams = gui.add_checkbox("Mapping cameras", initial_value=True)
            gts = gui.add_checkbox("Query ground truth", initial_value=True)

        def on_features(_e):
            with self._lock:
                self._feature_colors = bool(self._feature_box.value)
                self._update_splats()

        def on_cut(_e):
            with self._lock:
                self._cut = float(self._cut_slider.value)
                self._update_splats()

        self._feature_box.on_update(on_features)
        self._cut_slider.on_update(on_cut)
        cams.on_update(lambda _e: setattr(self.handles["/cameras/mapping"], "visible", cams.value))
        gts.on_update(lambda _e: setattr(self.handles["/queries/gt"], "visible", gts.value))
        self._est_folder = gui.add_folder("Estimates", order=2)
        with self._est_folder:
            gui.add_markdown("frusta per variant; lines to the ground truth coloured by error "
                             "(green <= 1 cm / 1 deg, red >= 10 cm / 5 deg); red ground truth: not localized")
        with gui.add_folder("Query", order=1):
            self._query_dd = gui.add_dropdown("query", [NONE] + list(self.queries), initial_value=NONE)
            self._variant_dd = gui.add_dropdown("variant", [NONE], initial_value=NONE)
            self._info = gui.add_markdown("click a query's frustum, or pick it above")
            blank = np.full((3 * self.panel_side // 4, self.panel_side, 3), 235, np.uint8)
            self._img_query = gui.add_image(blank, label="query image")
            self._img_render = gui.add_image(blank, label="render at the estimate")
            self._img_diff = gui.add_image(blank, label="|query - render|")

        def on_pick(_e):
            if self._selecting or self._query_dd.value == NONE:
                return
            v = self._variant_dd.value
            self.select_query(self._query_dd.value, None if v == NONE else v)

        self._query_dd.on_update(on_pick)
        self._variant_dd.on_update(on_pick)

    def _query_image(self, q: Query) -> np.ndarray:
        if q.image is None and q.frame is not None:
            try:
                q.image = q.frame.load_image()
            except GsplatlocError:
                q.image = None
        if q.image is None:
            return np.full((3 * self.panel_side // 4, self.panel_side, 3), 235, np.uint8)
        return _fit(np.asarray(q.image)[..., :3].astype(np.uint8), self.panel_side)

    def _render(self, R, t, q: Query, width: int, height: int) -> np.ndarray:
        from ..geometry import resize_intrinsics, viewmat

        K = resize_intrinsics(q.K, q.width, q.height, width, height)
        with torch.no_grad():
            out = self.map.render(torch.as_tensor(viewmat(R, t), dtype=torch.float32),
                                  torch.as_tensor(K, dtype=torch.float32), width, height)
        return (out.rgb.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)

    @staticmethod
    def _difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """|a - b| averaged over channels, x2, as a colour map (black: equal)."""
        from matplotlib import colormaps

        d = np.abs(a.astype(np.float32) - b.astype(np.float32)).mean(axis=2) / 255.0
        return (colormaps["inferno"](np.clip(2 * d, 0, 1))[..., :3] * 255).astype(np.uint8)

    @staticmethod
    def _info_markdown(info: dict) -> str:
        def num(v, fmt):
            if v is None or (isinstance(v, float) and math.isnan(v)):
                return "-"
            return "inf" if isinstance(v, float) and math.isinf(v) else format(v, fmt)

        lines = [f"**{info['name']}** ({info['variant']})"]
        if info["localized"] is None:
            lines.append("no estimate")
        else:
            lines.append("localized" if info["localized"] else "**not localized**")
            lines.append(f"error {num(info['translation_cm'], '.2f')} cm / {num(info['rotation_deg'], '.3f')} deg")
            lines.append(f"inliers {num(info['num_inliers'], 'd')}, time {num(info['time_s'], '.3f')} s")
            if info["reason"]:
                lines.append(f"reason: {info['reason']}")
        return "  \n".join(lines)

    def _initial_view(self) -> None:
        """Looking at the map's centre from above one of its sides."""
        up = self.up
        side = np.eye(3)[int(np.argmin(np.abs(up)))]
        side = side - (side @ up) * up
        side /= np.linalg.norm(side)
        pos = self.center + self.extent * (0.55 * side + 0.5 * up)
        cam = self.server.initial_camera
        cam.position = tuple(float(v) for v in pos)
        cam.look_at = tuple(float(v) for v in self.center)
        cam.up = tuple(float(v) for v in up)

