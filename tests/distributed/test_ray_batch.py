"""``gsplatloc localize|evaluate --ray`` on the session's real local Ray cluster (2 CPUs):
2 workers x 1 thread against the single-process command at 1 thread."""
from __future__ import annotations

import json
import os
import shutil
import sys

import numpy as np
import pytest

from gsplatloc.cli import main
from gsplatloc.localize.batch import confidence_path, read_pose_lines, unlocalized_path

pytestmark = pytest.mark.usefixtures("ray_cluster")
RAY = ["--ray", "local", "--workers", "2", "--threads-per-worker", "1"]


def _intrinsics(frames) -> str:
    K = frames[0].camera.K
    assert all(np.array_equal(f.camera.K, K) for f in frames), "the room's queries share one camera"
    return f"{K[0, 0]:.17g},{K[1, 1]:.17g},{K[0, 2]:.17g},{K[1, 2]:.17g}"


def test_two_workers_give_the_single_process_poses_bit_for_bit(room_map, room_scene, single_process_poses, tmp_path):
    text, lines, confidences = single_process_poses
    assert len(lines) >= 4, f"the single-process run localized only {len(lines)} queries"
    out = tmp_path / "POSES.txt"
    assert main(["localize", str(room_map[1]), str(room_scene.root), "--out", str(out), *RAY]) == 0
    assert out.read_text() == text  # same lines, same order (the scene's query order)
    assert confidence_path(out).read_text() == confidences


def test_a_corrupt_image_is_isolated_and_a_rerun_skips_what_is_done(room_map, room_scene, single_process_poses,
                                                                   tmp_path, capsys):
    _, expected, _ = single_process_poses
    frames = [f for f in room_scene.queries if f.name in expected][:3]
    folder = tmp_path / "images"
    folder.mkdir()
    paths = [shutil.copy(f.image_path, folder / f.name) for f in frames]
    broken = folder / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    inputs = [str(paths[0]), str(broken), *map(str, paths[1:])]
    out = tmp_path / "POSES.txt"
    cmd = ["localize", str(room_map[1]), *inputs, "--intrinsics", _intrinsics(frames), "--out", str(out), *RAY]

    assert main(cmd) == 0  # the job goes on
    assert list(read_pose_lines(out)) == [f.name for f in frames]
    assert read_pose_lines(out) == {f.name: expected[f.name] for f in frames}
    failed = unlocalized_path(out).read_text().splitlines()[1:]
    assert len(failed) == 1 and failed[0].startswith("broken.png ") and "image" in failed[0], failed

    # re-run: the done queries are not localized again (a line marked by hand stays as it
    # is); the repaired image is, and takes its place in input order
    marked = frames[0].name + " 1 0 0 0 7 7 7"
    out.write_text(out.read_text().replace(expected[frames[0].name], marked))
    shutil.copy(frames[2].image_path, broken)
    capsys.readouterr()
    assert main(cmd) == 0
    assert f"skipping {len(frames)} queries already in" in capsys.readouterr().out
    rerun = read_pose_lines(out)
    assert list(rerun) == [frames[0].name, "broken.png", frames[1].name, frames[2].name]
    assert rerun[frames[0].name] == marked
    assert rerun["broken.png"].split()[1:] == expected[frames[2].name].split()[1:]
    assert not unlocalized_path(out).exists()


def _dies_once(frame, marker):
    """An image loader that ends its worker process the first time it runs (``marker`` records it)."""

    def load():
        if not marker.exists():
            marker.touch()
            os._exit(1)
        return frame.load_image()

    return load


def test_a_worker_that_dies_mid_run_loses_no_query(room_map, room_scene, single_process_poses, tmp_path):
    from ray import cloudpickle

    from gsplatloc.distributed.batch import LocalizerPool
    from gsplatloc.distributed.cluster import WorkerShape

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the loaders above travel to the actors
    _, expected, _ = single_process_poses
    frames = [f for f in room_scene.queries if f.name in expected][:4]
    marker = tmp_path / "a-worker-died"
    items = [(f.name, _dies_once(f, marker) if i == 1 else f.load_image, (lambda f=f: f.camera.K))
             for i, f in enumerate(frames)]
    pool = LocalizerPool(room_map[1], WorkerShape(workers=2, threads=1))
    try:
        pool.wait_ready()
        results = pool.localize(items, "base", progress=False)
    finally:
        pool.close()
    assert marker.exists() and pool.resubmitted >= 1  # a worker did die with a query on it
    assert [r.pose_line() if r.localized else r.reason for r in results] == [expected[f.name] for f in frames]


def test_evaluate_on_ray_writes_the_single_process_report(room_map, room_scene, tmp_path):
    import torch

    outs = {"single": tmp_path / "single.json", "ray": tmp_path / "ray.json"}
    base = ["evaluate", str(room_map[1]), str(room_scene.root), "--variant", "base"]
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main([*base, "--out", str(outs["single"])]) == 0
    finally:
        torch.set_num_threads(n)
    assert main([*base, "--out", str(outs["ray"]), *RAY]) == 0
    single, ray_ = (json.loads(p.read_text()) for p in (outs["single"], outs["ray"]))
    for r in (single, ray_):
        for q in r["variants"]["base"]["per_query"]:
            q.pop("time_s")
        r["variants"]["base"].pop("timing_s")
    assert ray_ == single
