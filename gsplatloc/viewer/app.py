"""The viser viewer: the map's splats, the scene's cameras, estimates, the query panel and
the live hook (docs/viewer.md). Imported lazily (viser is an optional extra)."""
from __future__ import annotations

import threading
from typing import Any, Optional

import numpy as np

from ..errors import GsplatlocError
from . import require_viser
from .camera import ViewPose, apply_view, frame_view, overview, scene_frame
from .images import blank, difference, fit, render_at, thumbnail
from .nodes import add_frustum, draw_estimate, estimate_nodes, remove_nodes
from .panel import Panel
from .poses import read_report
from .records import (FAILED_COLOR, GT_COLOR, MAPPING_COLOR, Estimate, Query, estimate_info, info_markdown,
                      live_intrinsics, safe_key, variant_color)
from .sources import file_entries, pose_sources
from .splats import DEFAULT_MAX_SPLAT_SIZE, DEFAULT_MAX_SPLATS, cut_mask, size_mask, splat_arrays

# mapping frusta are drawn at this fraction of the query frusta's size
MAPPING_FRUSTUM = 0.8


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
    ``max_splat_size``: hide Gaussians whose largest axis is above this percentile of
    them (100: none). ``thumbnails``: show the cameras' images on their frusta (off: the
    frusta facing the first view would cover it).

    The first view (``first_view``) is the scene's first mapping camera: its pose and
    vertical field of view; without a scene, the map's centre seen from above one side.

    ``server`` is viser's :class:`viser.ViserServer`; ``close()`` stops it. The scene
    nodes are ``/map/gaussians``, ``/cameras/mapping/<i>``, ``/queries/gt/<key>``,
    ``/estimates/<variant>/<key>`` (frustum), ``/estimates/<variant>/error/<key>`` (line
    to the ground truth) and ``/estimates/<variant>/failed/<key>`` (label);
    ``handles`` maps these names to viser's handles.
    """

    def __init__(self, map, scene=None, poses=None, report=None, host: str = "127.0.0.1", port: int = 8080,
                 *, max_splats: Optional[int] = DEFAULT_MAX_SPLATS, max_cameras: int = 300, thumb_side: int = 128,
                 panel_side: int = 320, cut: float = 1.0, max_splat_size: float = DEFAULT_MAX_SPLAT_SIZE,
                 thumbnails: bool = False, device: str = "cpu", verbose: bool = False):
        viser = require_viser()
        self.map, self.scene = _load_map(map, device), _load_scene(scene)
        self.thumb_side, self.panel_side, self.max_cameras = int(thumb_side), int(panel_side), int(max_cameras)
        self.queries: dict[str, Query] = {}
        self.estimates: dict[str, dict[str, Estimate]] = {}
        self.handles: dict[str, Any] = {}
        self.selection: Optional[dict] = None
        self._lock = threading.RLock()
        self._report = read_report(report) if report is not None else {}
        self._pose_sources = pose_sources(poses, self._report)  # validated before the server starts
        self.splats = splat_arrays(self.map, max_splats)
        frames = list(self.scene.mapping) + list(self.scene.queries) if self.scene is not None else []
        self.frame = scene_frame(self.splats.centers, frames)
        self._heights = self.splats.centers.astype(np.float64) @ self.frame.up
        self._cut, self._max_splat_size, self._feature_colors = float(cut), float(max_splat_size), False
        self._thumbnails = bool(thumbnails)
        self._thumb_sources: dict[str, Any] = {}  # frustum name -> its frame (or image)
        self._thumbs: dict[str, Optional[np.ndarray]] = {}
        self.first_view = self._first_view()
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        try:
            self.server.scene.set_up_direction(tuple(float(v) for v in self.frame.up))
            self.panel = Panel(self, self._cut, self._max_splat_size, self._thumbnails, self.panel_side)
            self._add_map()
            self._add_scene_cameras()
            self._load_estimates()
            apply_view(self.server.initial_camera, self.first_view)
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
        with self._lock:
            if bool(on) != self._feature_colors:
                self._feature_colors = bool(on)
                self.panel.feature_box.value = self._feature_colors
                self._update_splats()

    def set_cut(self, cut: float) -> None:
        """Hide the Gaussians above fraction ``cut`` of the map's height (1: none)."""
        with self._lock:
            if float(cut) != self._cut:
                self._cut = float(cut)
                self.panel.cut_slider.value = min(self._cut, 1.0)
                self._update_splats()

    def set_max_splat_size(self, percentile: float) -> None:
        """Hide the Gaussians whose largest axis is above ``percentile`` (0..100) of them."""
        with self._lock:
            if float(percentile) != self._max_splat_size:
                self._max_splat_size = float(percentile)
                self.panel.size_slider.value = float(np.clip(self._max_splat_size, 0.0, 100.0))
                self._update_splats()

    def set_thumbnails(self, on: bool) -> None:
        """Show the mapping cameras' and queries' images on their frusta, or not."""
        with self._lock:
            if bool(on) != self._thumbnails:
                self._thumbnails = bool(on)
                self.panel.thumb_box.value = self._thumbnails
                for name in self._thumb_sources:
                    self.handles[name].image = self._thumb(name)

    def visible_mask(self) -> np.ndarray:
        """Bool [M]: the splats shown (below the cut and within the size limit)."""
        return cut_mask(self._heights, self._cut) & size_mask(self.splats.max_scales, self._max_splat_size)

    def select_query(self, name: str, variant: Optional[str] = None) -> dict:
        """Show query ``name`` in the panel (its image, the render at ``variant``'s
        estimate and their difference, and its numbers); returns those numbers."""
        with self._lock:
            if name not in self.queries:
                raise GsplatlocError(f"unknown query {name!r}")
            q = self.queries[name]
            if variant is None:
                cur = self.panel.variant_dd.value
                variant = cur if cur in self.estimates and name in self.estimates[cur] else next(
                    (v for v in self.estimates if name in self.estimates[v]), cur)
            est = self.estimates.get(variant, {}).get(name)
            img = self._query_image(q)
            render = diff = None
            if est is not None and est.localized and q.K is not None:
                render = render_at(self.map, est.R, est.t, q.K, (q.width, q.height), (img.shape[1], img.shape[0]))
                diff = difference(img, render)
            info = estimate_info(name, variant, est, render is not None)
            self.panel.show(name, variant, info_markdown(info), img, render, diff)
            self.selection = info
            return info

    # ------------------------------------------------------------------ map and cameras
    def _first_view(self) -> ViewPose:
        if self.scene is not None and len(self.scene.mapping):
            return frame_view(self.scene.mapping[0], self.splats.centers[self.visible_mask()],
                              0.25 * self.frame.extent)
        return overview(self.frame)

    def _add_map(self) -> None:
        s, mask = self.splats, self.visible_mask()
        self.handles["/map/gaussians"] = self.server.scene.add_gaussian_splats(
            "/map/gaussians", centers=s.centers[mask], covariances=s.covariances[mask], rgbs=s.rgbs[mask],
            opacities=s.opacities[mask])
        self.panel.splat_md.content = self._splat_text(mask)

    def _update_splats(self) -> None:
        s, mask = self.splats, self.visible_mask()
        rgbs = s.feature_rgbs if self._feature_colors else s.rgbs
        self.handles["/map/gaussians"].set_gaussians(s.centers[mask], s.covariances[mask], rgbs[mask],
                                                     s.opacities[mask])
        self.panel.splat_md.content = self._splat_text(mask)

    def _splat_text(self, mask: np.ndarray) -> str:
        return (f"**{int(mask.sum()):,}** of {self.splats.num_total:,} Gaussians shown "
                f"({len(self.splats):,} after level of detail)")

    def _add_scene_cameras(self) -> None:
        sc = self.server.scene
        for node in ("/cameras/mapping", "/queries/gt", "/estimates"):
            self.handles[node] = sc.add_frame(node, show_axes=False)
        if self.scene is None:
            return
        mapping = list(self.scene.mapping)
        if len(mapping) > self.max_cameras:
            mapping = [mapping[i] for i in np.linspace(0, len(mapping) - 1, self.max_cameras).round().astype(int)]
        for i, f in enumerate(mapping):
            name = f"/cameras/mapping/{i:05d}"
            self._thumb_sources[name] = f
            add_frustum(sc, self.handles, name, f.R, f.t, f, MAPPING_COLOR, MAPPING_FRUSTUM * self.frame.frustum_scale,
                        image=self._thumb(name))
        for f in self.scene.queries:
            q = Query(f.name, f"{len(self.queries):05d}_{safe_key(f.name)}", f.R, f.t, f.K, f.camera.width,
                      f.camera.height, frame=f)
            self.queries[f.name] = q
            self._draw_gt(q)
        self.panel.set_queries(self.queries)

    def _thumb(self, name: str) -> Optional[np.ndarray]:
        """Frustum ``name``'s thumbnail while thumbnails are on (read once), else None."""
        if not self._thumbnails:
            return None
        if name not in self._thumbs:
            self._thumbs[name] = thumbnail(self._thumb_sources[name], self.thumb_side)
        return self._thumbs[name]

    def _draw_gt(self, q: Query) -> None:
        name = f"/queries/gt/{q.key}"
        self._thumb_sources[name] = q.frame if q.frame is not None else q.image
        h = add_frustum(self.server.scene, self.handles, name, q.R, q.t, q, GT_COLOR, self.frame.frustum_scale,
                        image=self._thumb(name))
        h.on_click(lambda _e, n=q.name: self.select_query(n))

    def _new_query(self, name: str, K, image) -> Query:
        K, w, h = live_intrinsics(K, image, next(iter(self.queries.values()), None))
        q = Query(name, f"{len(self.queries):05d}_{safe_key(name)}", None, None, K, w, h,
                  image=None if image is None else np.asarray(image))
        self.queries[name] = q
        self.panel.set_queries(self.queries)
        return q

    def _query_image(self, q: Query) -> np.ndarray:
        if q.image is None and q.frame is not None:
            try:
                q.image = q.frame.load_image()
            except GsplatlocError:
                q.image = None
        if q.image is None:
            return blank(self.panel_side)
        return fit(np.asarray(q.image)[..., :3].astype(np.uint8), self.panel_side)

    # ------------------------------------------------------------------ estimates
    def _load_estimates(self) -> None:
        names = [f.name for f in self.scene.queries] if self.scene is not None else []
        for e in file_entries(self._pose_sources, self._report, names):
            with self._lock:
                q = self.queries.get(e.name) or self._new_query(e.name, None, None)
                est = Estimate(e.name, e.variant, e.localized, e.R, e.t, num_inliers=e.numbers.get("num_inliers"),
                               time_s=e.numbers.get("time_s"), reason=e.reason)
                self._set_errors(est, q)
                if e.R is None and "translation_cm" in e.numbers:  # numbers only (report without poses)
                    est.translation_cm = float(e.numbers["translation_cm"])
                    est.rotation_deg = float(e.numbers["rotation_deg"])
                self._put(est)

    @staticmethod
    def _set_errors(est: Estimate, q: Query) -> None:
        from ..evaluation.metrics import pose_error

        if q.R is None:
            return
        if not est.localized:
            est.translation_cm = est.rotation_deg = float("inf")
            return
        dt, dr = pose_error(est.R, est.t, q.R, q.t)
        est.translation_cm, est.rotation_deg = 100.0 * dt, dr

    def _variant_node(self, variant: str) -> str:
        node = f"/estimates/{safe_key(variant)}"
        if node not in self.handles:
            self.handles[node] = self.server.scene.add_frame(node, show_axes=False)
        self.panel.add_variant(variant, self.handles[node])
        return node

    def _put(self, est: Estimate) -> None:
        base = self._variant_node(est.variant)
        old = self.estimates.setdefault(est.variant, {}).get(est.name)
        if old is not None:
            self._remove_drawing(old)
        self.estimates[est.variant][est.name] = est
        q = self.queries[est.name]
        # a query without ground truth shows its image on the estimate's frustum
        thumb = thumbnail(q.image, self.thumb_side) if q.R is None and q.image is not None else None
        h = draw_estimate(self.server.scene, self.handles, base, q, est,
                          variant_color(est.variant, len(self.estimates)), self.frame.frustum_scale, thumb)
        if h is not None:
            h.on_click(lambda _e, n=est.name, v=est.variant: self.select_query(n, v))
        self._recolor_gt(q)

    def _remove_drawing(self, est: Estimate) -> None:
        remove_nodes(self.handles, estimate_nodes(f"/estimates/{safe_key(est.variant)}", self.queries[est.name].key))

    def _recolor_gt(self, q: Optional[Query] = None) -> None:
        """A ground-truth frustum is red when no variant localized its query."""
        for q in [q] if q is not None else self.queries.values():
            h = self.handles.get(f"/queries/gt/{q.key}")
            if h is None:
                continue
            ests = [v[q.name] for v in self.estimates.values() if q.name in v]
            failed = bool(ests) and not any(e.localized for e in ests)
            h.color = FAILED_COLOR if failed else GT_COLOR


def _load_map(map, device: str):
    from ..mapping import GaussianMap

    return map if isinstance(map, GaussianMap) else GaussianMap.load(map, device=device)


def _load_scene(scene):
    if scene is None or hasattr(scene, "queries"):
        return scene
    from ..data import load_scene

    return load_scene(scene)
