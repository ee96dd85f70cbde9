"""The viewer's GUI panel: the *Map* folder (Gaussians shown, colouring, cut height, splat
size, visibility), *Estimates* (a checkbox per variant) and *Query* (a query's image, the
render at its estimate, their difference and its numbers)."""
from __future__ import annotations

from typing import Optional

import numpy as np

from .images import blank
from .records import NONE


class Panel:
    """The GUI of ``viewer`` (a :class:`~gsplatloc.viewer.app.Viewer`): its widgets call
    the viewer's ``set_feature_colors``, ``set_cut``, ``set_max_splat_size``,
    ``set_thumbnails`` and ``select_query``; the viewer writes the panel's texts and images."""

    def __init__(self, viewer, cut: float, max_splat_size: float, thumbnails: bool, panel_side: int):
        self.viewer, self.gui = viewer, viewer.server.gui
        self.variant_boxes: dict = {}
        self.selecting = False  # set while the viewer moves the dropdowns itself
        self._map_folder(cut, max_splat_size, thumbnails)
        self.est_folder = self.gui.add_folder("Estimates", order=2)
        with self.est_folder:
            self.gui.add_markdown("frusta per variant; lines to the ground truth coloured by error "
                                  "(green <= 1 cm / 1 deg, red >= 10 cm / 5 deg); red ground truth: not localized")
        self._query_folder(panel_side)

    def _map_folder(self, cut: float, max_splat_size: float, thumbnails: bool) -> None:
        gui, v = self.gui, self.viewer
        with gui.add_folder("Map", order=0):
            self.splat_md = gui.add_markdown("")
            self.feature_box = gui.add_checkbox("Colour by descriptor (PCA)", initial_value=False,
                                                hint="the first 3 principal components of the 64-D features as RGB")
            self.cut_slider = gui.add_slider("Cut above height", min=0.0, max=1.0, step=0.01,
                                             initial_value=min(cut, 1.0),
                                             hint="hide Gaussians above this fraction of the map's height")
            self.size_slider = gui.add_slider(
                "Max splat size (percentile)", min=0.0, max=100.0, step=0.5,
                initial_value=float(np.clip(max_splat_size, 0.0, 100.0)),
                hint="hide Gaussians whose largest axis is above this percentile of all (100: none)")
            cams = gui.add_checkbox("Mapping cameras", initial_value=True)
            gts = gui.add_checkbox("Query ground truth", initial_value=True)
            self.thumb_box = gui.add_checkbox("Camera thumbnails", initial_value=thumbnails,
                                              hint="the cameras' images on their frusta")
        self.feature_box.on_update(lambda _e: v.set_feature_colors(self.feature_box.value))
        self.cut_slider.on_update(lambda _e: v.set_cut(self.cut_slider.value))
        self.size_slider.on_update(lambda _e: v.set_max_splat_size(self.size_slider.value))
        cams.on_update(lambda _e: setattr(v.handles["/cameras/mapping"], "visible", cams.value))
        gts.on_update(lambda _e: setattr(v.handles["/queries/gt"], "visible", gts.value))
        self.thumb_box.on_update(lambda _e: v.set_thumbnails(self.thumb_box.value))

    def _query_folder(self, panel_side: int) -> None:
        gui = self.gui
        with gui.add_folder("Query", order=1):
            self.query_dd = gui.add_dropdown("query", [NONE], initial_value=NONE)
            self.variant_dd = gui.add_dropdown("variant", [NONE], initial_value=NONE)
            self.info = gui.add_markdown("click a query's frustum, or pick it above")
            self.img_query = gui.add_image(blank(panel_side), label="query image")
            self.img_render = gui.add_image(blank(panel_side), label="render at the estimate")
            self.img_diff = gui.add_image(blank(panel_side), label="|query - render|")

        def on_pick(_e):
            if self.selecting or self.query_dd.value == NONE:
                return
            v = self.variant_dd.value
            self.viewer.select_query(self.query_dd.value, None if v == NONE else v)

        self.query_dd.on_update(on_pick)
        self.variant_dd.on_update(on_pick)

    def add_variant(self, variant: str, node) -> None:
        """A visibility checkbox for ``variant``'s scene node ``node`` (once)."""
        if variant in self.variant_boxes:
            return
        with self.est_folder:
            box = self.gui.add_checkbox(f"{variant}", initial_value=True, hint=f"show the {variant} estimates")
        box.on_update(lambda _e: setattr(node, "visible", box.value))
        self.variant_boxes[variant] = box
        self.variant_dd.options = list(self.variant_boxes)

    def set_queries(self, names) -> None:
        self.query_dd.options = [NONE] + list(names)

    def show(self, name: str, variant: str, markdown: str, image: np.ndarray, render: Optional[np.ndarray],
             diff: Optional[np.ndarray]) -> None:
        """Show a query in the *Query* folder (``render``/``diff`` None: blank)."""
        self.selecting = True
        try:
            if variant in self.variant_dd.options:
                self.variant_dd.value = variant
            self.query_dd.value = name
        finally:
            self.selecting = False
        empty = np.full_like(image, 235)
        self.img_query.image = image
        self.img_render.image = render if render is not None else empty
        self.img_diff.image = diff if diff is not None else empty
        self.info.content = markdown
