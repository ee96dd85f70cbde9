"""What a structure-from-motion run did: :class:`SfmReport` (also ``scene.json["sfm"]``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from ..util import to_jsonable

__all__ = ["SfmReport"]


@dataclass
class SfmReport:
    """What :func:`~gsplatloc.sfm.pipeline.run_sfm` did. Times in seconds, reprojection error in pixels."""

    out: Path
    num_images: int  # images given to SfM (after unreadable ones were left out)
    num_registered: int  # images in the kept model (= mapping + queries)
    unregistered: list[str]  # images not in the kept model (in a smaller model, or none)
    num_points: int  # points3D of the scene (from mapping images only when there are queries)
    num_points_sfm: int  # points of the SfM model (all registered images)
    mean_reprojection_error: float  # of the SfM model, px
    time_s: float  # the whole run
    matcher: str  # "exhaustive" or "sequential"
    matcher_reason: str
    num_models: int  # models pycolmap made (the largest is kept)
    queries: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    cameras: list[dict] = field(default_factory=list)  # SfM cameras (model, size, params, images)
    stage_times: dict = field(default_factory=dict)
    num_pairs: int = 0  # image pairs matched
    num_verified_pairs: int = 0  # pairs with a verified two-view geometry
    reused: bool = False  # steps 2-4 came from the work folder
    frames_from_video: int = 0
    skipped_blurry: list[int] = field(default_factory=list)  # video frame indices skipped as blurry

    @property
    def num_mapping(self) -> int:
        return self.num_registered - len(self.queries)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        d["num_mapping"] = self.num_mapping
        return to_jsonable(d)

    def summary(self) -> str:
        return (f"sfm: {self.num_registered}/{self.num_images} images registered "
                f"({self.num_mapping} mapping, {len(self.queries)} query), {self.num_points} points "
                f"({self.num_points_sfm} in the SfM model), reprojection error "
                f"{self.mean_reprojection_error:.3f} px, {self.matcher} matching, {self.time_s:.1f} s -> {self.out}")
