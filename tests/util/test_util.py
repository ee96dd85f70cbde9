"""Shared helpers: self-checking configs, atomic writes, JSON, device names."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gsplatloc.errors import GsplatlocError
from gsplatloc.localize import LocalizerConfig, PnPConfig, WarpConfig
from gsplatloc.mapping import DensifyConfig, TrainConfig
from gsplatloc.util import atomic_path, atomic_write_text, check_writable, to_jsonable, write_json
from gsplatloc.util.config import ConfigError
from gsplatloc.util.device import check_device_name


@pytest.mark.parametrize("make, field", [
    (lambda: TrainConfig(render_side=0), "render_side"),
    (lambda: TrainConfig(feature_side=320.5), "feature_side"),
    (lambda: TrainConfig(iterations=0), "iterations"),
    (lambda: TrainConfig(iterations=10.5), "iterations"),
    (lambda: TrainConfig(sh_degree=4), "sh_degree"),
    (lambda: TrainConfig(feature_fraction=1.5), "feature_fraction"),
    (lambda: TrainConfig(opaque_weight=float("nan")), "opaque_weight"),
    (lambda: WarpConfig(solver="lm"), "solver"),
    (lambda: WarpConfig(iterations=(10, -1)), "iterations"),
    (lambda: WarpConfig(levels=0), "levels"),
    (lambda: LocalizerConfig(ratio=1.5), "ratio"),
    (lambda: LocalizerConfig(top_k=0), "top_k"),
    (lambda: LocalizerConfig(verify_ncc=3.0), "verify_ncc"),
    (lambda: LocalizerConfig(backend="opengl"), "backend"),
    (lambda: PnPConfig(min_inliers=0), "min_inliers"),
    (lambda: PnPConfig(max_reproj_error=-1.0), "max_reproj_error"),
    (lambda: DensifyConfig(refine_every=0), "refine_every"),
])
def test_config_typos_fail_at_construction(make, field):
    with pytest.raises(ConfigError) as e:
        make()
    msg = str(e.value)
    assert "\n" not in msg and field in msg, msg
    assert isinstance(e.value, GsplatlocError) and isinstance(e.value, ValueError)


def test_literal_error_lists_the_choices():
    from gsplatloc.serve.config import ServeConfig

    with pytest.raises(ConfigError, match="'coarse', 'base', 'fine'"):
        ServeConfig(variant="full")


def test_valid_configs_construct_and_replace(monkeypatch):
    """Valid settings construct and replace re-validates; the "off" values (None) and the
    other solver then act as documented where the stages read them."""
    import dataclasses

    import torch

    from gsplatloc.localize import Localizer
    from gsplatloc.localize import warp
    from gsplatloc.localize.matching import match_descriptors

    cfg = TrainConfig(iterations=10, feature_weight=0.0, device="cpu")
    assert dataclasses.replace(cfg, iterations=20) == TrainConfig(iterations=20, feature_weight=0.0, device="cpu")
    with pytest.raises(ConfigError):
        dataclasses.replace(cfg, iterations=-1)  # replace re-validates
    off = LocalizerConfig(ratio=None, verify_ncc=None, max_side=None)
    # ratio None: no Lowe test, so a keypoint between two equally similar targets keeps its match
    desc = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [1.0, 1.0]]), dim=-1)
    targets = torch.nn.functional.normalize(torch.tensor([[1.0, 0.05], [1.0, -0.05], [0.0, 1.0]]), dim=-1)
    assert match_descriptors(desc, targets, ratio=off.ratio).query_idx.tolist() == [0, 1]
    assert match_descriptors(desc, targets, ratio=LocalizerConfig().ratio).query_idx.tolist() == [1]
    # max_side None: the query keeps its size (a max_side below it resizes it)
    img, K = np.zeros((96, 128, 3), np.uint8), np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    img2, K2, s = Localizer._prepare(img, K, off.max_side)
    assert img2.shape == img.shape and s == 1.0 and np.array_equal(K2, K)
    assert Localizer._prepare(img, K, 64)[0].shape == (48, 64, 3)
    # solver "adam": the refinement runs the Adam solver
    monkeypatch.setattr(warp, "refine_adam", lambda *a: "adam")
    monkeypatch.setattr(warp, "refine_gauss_newton", lambda *a: "gn")
    assert warp.refine(*[None] * 7, cfg=WarpConfig(solver="adam")) == "adam"


def test_device_names():
    for ok in ("auto", "cpu", "cuda", "cuda:1"):
        assert check_device_name(ok) == ok
    for bad in ("gpu", "cuda:x", "CPU"):
        with pytest.raises(GsplatlocError, match="unknown device"):
            check_device_name(bad)
    with pytest.raises(GsplatlocError):
        TrainConfig(device="gpu")


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    path = tmp_path / "out.txt"
    atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half-written")
            raise RuntimeError("interrupted")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]  # no temporary left


def test_atomic_path_keeps_the_suffix(tmp_path):
    with atomic_path(tmp_path / "fig.png") as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path and tmp.name != "fig.png"
        tmp.write_bytes(b"x")
    assert (tmp_path / "fig.png").read_bytes() == b"x"


def test_json_numpy_paths_and_non_finite(tmp_path):
    obj = {"a": np.float32(1.5), "b": np.arange(3), "c": (1, 2), "p": tmp_path,
           "inf": math.inf, "ninf": np.float64(-np.inf), 3: np.int64(7), "ok": np.bool_(True)}
    out = to_jsonable(obj)
    assert out["a"] == 1.5 and out["b"] == [0, 1, 2] and out["c"] == [1, 2] and out["3"] == 7
    assert out["p"] == str(tmp_path) and out["ok"] is True
    path = write_json(obj, tmp_path / "x.json")
    back = json.loads(path.read_text())
    assert back["inf"] == math.inf and back["ninf"] == -math.inf  # written as Infinity, read back


def test_check_writable(tmp_path):
    assert check_writable(tmp_path / "sub" / "poses.txt") == tmp_path / "sub" / "poses.txt"
    assert (tmp_path / "sub").is_dir() and not list((tmp_path / "sub").iterdir())  # probe removed
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(GsplatlocError, match="cannot write") as e:
        check_writable(blocker / "poses.txt", "poses file")
    assert "\n" not in str(e.value)
    with pytest.raises(GsplatlocError, match="is a folder"):
        check_writable(tmp_path)


def test_usable_cpus_follows_affinity_and_cgroup_quota(tmp_path, monkeypatch):
    """The worker's thread count: the affinity mask, capped by a cgroup CPU quota
    (v2 cpu.max, v1 cfs files, rounded up); no quota leaves the mask."""
    import os

    from gsplatloc.util.device import usable_cpus

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))
    assert usable_cpus(str(tmp_path / "none")) == 16
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "cpu.max").write_text("150000 100000\n")
    assert usable_cpus(str(v2)) == 2
    (v2 / "cpu.max").write_text("max 100000\n")
    assert usable_cpus(str(v2)) == 16
    v1 = tmp_path / "v1" / "cpu"
    v1.mkdir(parents=True)
    (v1 / "cpu.cfs_quota_us").write_text("300000\n")
    (v1 / "cpu.cfs_period_us").write_text("100000\n")
    assert usable_cpus(str(tmp_path / "v1")) == 3
    (v1 / "cpu.cfs_quota_us").write_text("-1\n")
    assert usable_cpus(str(tmp_path / "v1")) == 16
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    (v2 / "cpu.max").write_text("800000 100000\n")
    assert usable_cpus(str(v2)) == 2
