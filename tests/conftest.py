"""Shared fixtures: the generated room at low resolution and a map trained on it once
per test session (mapping and localization tests both use it)."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from helpers import ROOM, TRAIN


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

    seed = int(os.environ.get("GSPLATLOC_TEST_SEED", "0"))  # another build of the map: limits hold over seeds 0-7
    torch.manual_seed(seed)
    out = tmp_path_factory.mktemp("map") / "m"
    gm = build_map(room_scene, TrainConfig(**TRAIN, seed=seed), out=out, progress=False)
    return gm, out


@pytest.fixture(scope="session")
def room_localizer(room_map):
    from gsplatloc.localize import Localizer

    return Localizer(room_map[0], device="cpu")


@pytest.fixture()
def rng():
    return np.random.default_rng(0)
