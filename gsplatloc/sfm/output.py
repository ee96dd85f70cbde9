"""Steps 5-7 of :mod:`gsplatloc.sfm.pipeline` after the query split: the scene's points,
its undistorted frames and the canonical scene written with the SfM report."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..data.readers.common import reconstruction_points
from ..data.scene import Frame
from ..data.writer import write_canonical_scene
from ..geometry import orthonormalize
from .job import SfmJob
from .images import InputImages
from .reconstruct import mapping_only_points
from .report import SfmReport
from .workdir import patch_scene_json

__all__ = ["scene_frames", "scene_points", "write_scene"]


def scene_points(job: SfmJob, rec, qset: set[str], sfm_dir: Path, options: dict,
                 num_registered: int) -> tuple[np.ndarray, np.ndarray]:
    """Step 5's points: xyz [P,3] float64, rgb [P,3] uint8 of the SfM model, or with
    queries, re-triangulated from the mapping images only."""
    t = time.time()
    point_rec = rec
    if qset:
        point_rec = mapping_only_points(job.pycolmap, rec, qset, job.db_path, sfm_dir, job.work, options,
                                        job.num_threads)
        job.say(f"queries: {len(qset)} of {num_registered} registered images"
                + (f" (every {job.query_every}-th)" if job.queries is None else " (listed)")
                + f"; points3D re-triangulated from the {num_registered - len(qset)} mapping images: "
                f"{point_rec.num_points3D()} points (SfM model: {rec.num_points3D()}), {time.time() - t:.1f} s")
    job.stage["queries"] = time.time() - t
    return reconstruction_points(point_rec)


def scene_frames(rec, reg_ids: list[int], qset: set[str], sfm_dir: Path,
                 undistort: str) -> tuple[list[Frame], list[Frame], list[dict]]:
    """Step 6: (mapping frames, query frames, both sorted by name; camera report), each
    frame with its PINHOLE camera and the Distortion the writer removes."""
    from ..data.readers.colmap import camera_to_pinhole

    cams, cam_report = {}, []
    for cid, c in rec.cameras.items():
        cams[cid] = camera_to_pinhole(c.model.name, c.width, c.height, c.params, undistort,
                                      where=f"SfM camera {cid}")
        native = cams[cid][0]
        cam_report.append({"camera_id": int(cid), "model": c.model.name, "width": int(c.width),
                           "height": int(c.height), "params": [float(v) for v in c.params],
                           "pinhole": [native.fx, native.fy, native.cx, native.cy],
                           "images": sum(1 for i in reg_ids if rec.image(i).camera_id == cid)})
    mapping, query_frames = [], []
    for i in reg_ids:
        im = rec.image(i)
        pose = im.cam_from_world()
        native, dist = cams[im.camera_id]
        fr = Frame(name=im.name, image_path=sfm_dir / im.name, camera=native,
                   R=orthonormalize(np.asarray(pose.rotation.matrix(), np.float64)),
                   t=np.asarray(pose.translation, np.float64), native=native, distortion=dist)
        (query_frames if im.name in qset else mapping).append(fr)
    mapping.sort(key=lambda f: f.name)
    query_frames.sort(key=lambda f: f.name)
    return mapping, query_frames, cam_report


def write_scene(job: SfmJob, report: SfmReport, images: InputImages, mapping, query_frames, points, colors,
                options: dict, key: dict, has_queries: bool, t: float) -> None:
    """Step 7: the canonical scene with the report in ``scene.json["sfm"]`` (final times
    patched in after writing); ``t``: when step 6 started."""
    scene_meta = {
        "name": job.name or (job.src.stem if images.from_video else job.src.resolve().name),
        "units": "sfm",
        "source": str(job.src.resolve()),
        "sfm": {
            **report.to_dict(),
            "tool": f"pycolmap {job.pycolmap.__version__} (SIFT, incremental mapping)",
            "options": options,
            "points3D": ("re-triangulated from mapping images only (query frames de-registered, poses fixed)"
                         if has_queries else "the SfM model's points (no queries)"),
            "undistortion": f"{job.undistort}: {job.camera_model} -> PINHOLE, same image size",
            "query_every": job.query_every,
            "cache_key": key,
        },
    }
    scene_meta["sfm"].pop("out", None)
    write_canonical_scene(job.out, mapping, query_frames, points, colors, meta=scene_meta, overwrite=job.overwrite)
    job.stage["write"] = time.time() - t
    report.time_s = time.time() - job.t_start
    patch_scene_json(job.out, {"time_s": report.time_s, "stage_times": job.stage})  # final times
    job.say(f"scene: {len(mapping)} mapping + {len(query_frames)} query images (PINHOLE, undistorted), "
            f"{len(points)} points -> {job.out}, {job.stage['write']:.1f} s")
    job.say(report.summary()[len("sfm: "):])
