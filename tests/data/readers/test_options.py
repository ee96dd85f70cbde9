"""Reader options: a typo'd or foreign option is a one-line error naming it and the
reader's accepted options; the common query options pass every reader; string options
with fixed choices are checked at the entry."""
from __future__ import annotations

import inspect

import numpy as np
import pytest

from gsplatloc.errors import SceneError
from gsplatloc.data import load_scene
from gsplatloc.data.readers.registry import COMMON_OPTIONS, FORMATS, _module, reader_options
from helpers import one_line_error
from scene_writers import write_png


def test_typo_option_fails_with_the_accepted_ones(colmap_scene):
    root = colmap_scene[0]
    with pytest.raises(SceneError) as e:
        load_scene(root, test_evrey=2)
    msg = one_line_error(e, "'test_evrey'", "colmap reader", "accepted:", "test_every", "undistort")
    assert "test_list" in msg
    with pytest.raises(SceneError) as e:
        load_scene(root, format="colmap", nvm_image_size=(64, 48))  # a cambridge option
    one_line_error(e, "'nvm_image_size'", "colmap")


def test_common_options_pass_every_reader(colmap_scene):
    root = colmap_scene[0]
    assert set(COMMON_OPTIONS) == {"test_every", "query_every"}
    # build-map --query-every passes both spellings whatever the format: the colmap reader
    # takes test_every and ignores query_every
    scene = load_scene(root, query_every=2, test_every=2)
    assert len(scene.frames) == 3


def test_no_reader_swallows_options():
    for fmt in FORMATS:
        params = inspect.signature(_module(fmt).read).parameters.values()
        assert not any(p.kind is p.VAR_KEYWORD for p in params), fmt
        assert reader_options(fmt), fmt


def test_unknown_option_of_the_images_reader_runs_no_sfm(tmp_path):
    photos = tmp_path / "photos"
    write_png(photos / "a.png", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SceneError) as e:
        load_scene(photos, matchr="sequential")
    one_line_error(e, "'matchr'", "images reader", "matcher")
    assert not (tmp_path / ".photos.gsplatloc-sfm").exists()


def test_fixed_choices_are_checked(colmap_scene):
    root = colmap_scene[0]
    with pytest.raises(SceneError) as e:
        load_scene(root, undistort="crp")
    one_line_error(e, "undistort", "'crp'", "crop, keep")
