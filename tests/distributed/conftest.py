"""One real local Ray cluster (2 CPUs) for every test of this folder, shut down at the end
of the session; the tests skip only where Ray is not installed."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def ray_cluster():
    import logging

    ray = pytest.importorskip("ray", reason="Ray is not installed: pip install 'gsplatloc[ray]' (make test does)")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    yield
    try:
        from ray import serve

        serve.shutdown()
    finally:
        ray.shutdown()


@pytest.fixture(scope="session")
def single_process_poses(room_map, room_scene, tmp_path_factory):
    """POSES.txt of the single-process ``gsplatloc localize`` on the room's queries at 1
    thread (the Ray workers' thread count): (its text, {name: line}, the confidence file's text)."""
    import torch

    from gsplatloc.cli import main
    from gsplatloc.localize.batch import confidence_path, read_pose_lines

    out = tmp_path_factory.mktemp("single") / "POSES.txt"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["localize", str(room_map[1]), str(room_scene.root), "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(n)
    return out.read_text(), read_pose_lines(out), confidence_path(out).read_text()
