"""Shared fixtures: the generated room at low resolution, a map trained on it once per
test session (mapping and localization tests both use it) and its queries localized once."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from helpers import MADE_SCENE_ARGS, ROOM, TRAIN, LocalizeCache


@pytest.fixture(scope="session")
def room_scene(tmp_path_factory):
    from gsplatloc.data import load_scene
    from gsplatloc.synthetic import make_scene

    out = make_scene(tmp_path_factory.mktemp("room") / "scene", seed=3, **ROOM)
    return load_scene(out)


@pytest.fixture(scope="session")
def room_map(room_scene, tmp_path_factory):
    """(GaussianMap, map folder) after a short training run on the room."""
    from gsplatloc.mapping import TrainConfig, build_map

    # another build of the map; the trained-map limits are set over seeds 0-2 x the CPU paths x
    # 1-2 threads (benchmarks/trained_map_margins.py)
    seed = int(os.environ.get("GSPLATLOC_TEST_SEED", "0"))
    torch.manual_seed(seed)
    out = tmp_path_factory.mktemp("map") / "m"
    gm = build_map(room_scene, TrainConfig(**TRAIN, seed=seed), out=out, progress=False)
    return gm, out


@pytest.fixture(scope="session")
def room_localizer(room_map):
    from gsplatloc.localize import Localizer

    return Localizer(room_map[0], device="cpu")


@pytest.fixture(scope="session")
def room_evaluation(room_localizer, room_scene):
    """(report, {variant: [result per query]}) of Coarse, Base and Fine on the room's queries,
    once per session (``evaluate``): for tests that only read them."""
    from gsplatloc.evaluation.evaluate import evaluate
    from gsplatloc.localize import VARIANTS

    return evaluate(room_localizer, room_scene, VARIANTS, progress=False, return_results=True)


@pytest.fixture(scope="session")
def room_localized(room_localizer, room_scene, room_evaluation):
    """The session's :class:`helpers.LocalizeCache` of ``room_localizer``: ``room_localized(frame,
    variant, prior)``, each (query, variant, prior) localized once."""
    cache = LocalizeCache(room_localizer)
    cache.seed(room_scene.queries, room_evaluation[1])
    return cache


@pytest.fixture(scope="session")
def made_scene(tmp_path_factory):
    """``gsplatloc make-scene OUT --seed 3`` as a user runs it (a real subprocess, the
    full-size room), once per session: (CompletedProcess, OUT). The make-scene tests
    (tests/synthetic/test_make_scene_cli.py) and docs/cli.md's make-scene example
    (tests/cli/test_cli_examples.py) both read it."""
    import subprocess
    import sys
    from pathlib import Path

    gsplatloc = Path(sys.executable).with_name("gsplatloc")
    if not gsplatloc.is_file():
        pytest.skip("the gsplatloc command is not installed beside this Python")
    out = tmp_path_factory.mktemp("made_scene") / "new" / "new_scene"  # its parent missing too
    args = [str(gsplatloc), "make-scene", str(out), *MADE_SCENE_ARGS]
    return subprocess.run(args, capture_output=True, text=True, timeout=300), out


@pytest.fixture()
def rng():
    return np.random.default_rng(0)


@pytest.fixture(params=["scalar", "avx2", "avx512"])
def cpu_target(request):
    """Runs the test with the compiled kernels of one CPU target (gsplatloc.compiled.target);
    a target this CPU cannot run skips with the reason, as does a machine where the
    default build fails (test_render_cpp's first test fails there); a runnable target whose
    build fails fails."""
    from gsplatloc import compiled

    why = compiled.target_unavailable(request.param)
    if why is not None:
        pytest.skip(why)
    ok, why = compiled.cpp_status()
    if not ok:
        pytest.skip(f"compiled backend unavailable: {why}")
    with compiled.target(request.param):
        ok, why = compiled.cpp_status()
        if not ok:
            pytest.fail(why)
        yield request.param
