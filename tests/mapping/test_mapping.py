"""Feature-3DGS training on the generated room: quality rises, checkpoints resume,
densification does what 3DGS does."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from gsplatloc.errors import MapError
from gsplatloc.mapping import DensifyConfig, DensifyStrategy, GaussianMap, TrainConfig, build_map
from gsplatloc.mapping.trainer import Trainer, evaluate_views, initial_map, prepare_views, scene_extent

from helpers import TRAIN


def test_training_raises_query_psnr_and_feature_similarity(room_scene, room_map):
    gm, out = room_map
    cfg = TrainConfig(**TRAIN).resolved()
    rng = np.random.default_rng(0)
    views = prepare_views(room_scene.mapping, cfg, progress=False, with_depth=True)
    qviews = prepare_views(room_scene.queries, cfg, progress=False)
    noisy = dataclasses.replace(room_scene, points=room_scene.points + rng.normal(0, 0.02, room_scene.points.shape))
    init = Trainer(initial_map(noisy, cfg, views, rng), views, cfg, scene_extent(room_scene.mapping))
    before = evaluate_views(init, qviews)
    after = gm.meta["training"]["query"]
    # held-out views: clearly better colour and features than the initial Gaussians
    assert after["psnr"] > before["psnr"] + 4.0, (before, after)
    assert after["psnr"] > 22.0
    # descriptors start from the XFeat maps of the views seeing each point (a strong
    # initialisation); training keeps them there while the Gaussians move and multiply
    assert after["feature_cosine"] > 0.8
    assert after["feature_cosine"] > before["feature_cosine"] - 0.03, (before, after)
    # the map file holds what was trained, with the figures in map.json
    meta = json.loads((out / "map.json").read_text())
    assert meta["num_gaussians"] == len(gm) and meta["descriptor_dim"] == 64
    assert meta["training"]["query"]["psnr"] == pytest.approx(after["psnr"])
    assert not (out / "checkpoint.pt").exists()


def test_features_distil_from_zero(tiny_scene):
    """From zero descriptors, training makes rendered features approach the XFeat maps."""
    cfg = TrainConfig(iterations=80, max_side=128, feature_max_side=128, device="cpu", feature_init="zero",
                      lr_features=2e-2, evaluate=False).resolved()
    views = prepare_views(tiny_scene.mapping, cfg, progress=False)
    tr = Trainer(initial_map(tiny_scene, cfg, views, np.random.default_rng(0)), views, cfg,
                 scene_extent(tiny_scene.mapping))
    before = evaluate_views(tr, views)["feature_cosine"]
    while tr.step < cfg.iterations:
        tr.train_step()
    after = evaluate_views(tr, views)["feature_cosine"]
    assert before == pytest.approx(0.0, abs=1e-6)
    assert after > 0.6, after


def test_feature_init_sampled_is_closer_than_zero(room_scene):
    cfg = TrainConfig(**TRAIN).resolved()
    views = prepare_views(room_scene.mapping, cfg, progress=False, with_depth=True)
    gm = initial_map(room_scene, cfg, views, np.random.default_rng(0))
    seen = gm.features.norm(dim=1) > 0
    assert seen.float().mean() > 0.5  # most points are seen by some view
    assert torch.allclose(gm.features[seen].norm(dim=1), torch.ones(()), atol=1e-4)


@pytest.fixture()
def tiny_scene(tmp_path):
    from gsplatloc.data import load_scene
    from gsplatloc.synthetic import make_scene

    return load_scene(make_scene(tmp_path / "tiny", seed=1, width=128, height=96, num_mapping=6, num_query=2))


def _interrupt_at(monkeypatch, step: int):
    """Make training raise KeyboardInterrupt (Ctrl-C) when it reaches ``step``; returns
    the real train_step, to put back."""
    real_step = Trainer.train_step

    def interrupting(self):
        if self.step == step:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", interrupting)
    return real_step


def test_interrupted_training_resumes_to_the_same_map(tiny_scene, tmp_path, monkeypatch):
    cfg = TrainConfig(iterations=24, max_side=128, feature_max_side=128, device="cpu", checkpoint_every=8,
                      evaluate=False)
    ref = build_map(tiny_scene, cfg, out=tmp_path / "ref", progress=False)

    real_step = _interrupt_at(monkeypatch, 13)
    with pytest.raises(KeyboardInterrupt):
        build_map(tiny_scene, cfg, out=tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    assert not (tmp_path / "run" / "map.ply").exists()  # no half map
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["step"] == 13
    monkeypatch.setattr(Trainer, "train_step", real_step)
    resumed = build_map(tiny_scene, cfg, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    for k, v in ref.tensors().items():
        assert torch.allclose(v, resumed.tensors()[k], atol=1e-5), k
    GaussianMap.load(tmp_path / "run")


def test_checkpoint_with_other_settings_is_not_resumed(tiny_scene, tmp_path, monkeypatch):
    cfg = TrainConfig(iterations=10, max_side=128, feature_max_side=128, device="cpu", checkpoint_every=5,
                      evaluate=False)
    real_step = _interrupt_at(monkeypatch, 6)
    with pytest.raises(KeyboardInterrupt):
        build_map(tiny_scene, cfg, out=tmp_path / "m", progress=False)
    monkeypatch.setattr(Trainer, "train_step", real_step)
    other = dataclasses.replace(cfg, seed=5)
    steps = []
    monkeypatch.setattr(Trainer, "train_step", lambda self: (steps.append(self.step), real_step(self))[1])
    build_map(tiny_scene, other, out=tmp_path / "m", progress=False)
    assert steps[0] == 0  # started afresh


def test_downsample_feature_loss_runs(tiny_scene):
    cfg = TrainConfig(iterations=3, max_side=128, feature_max_side=128, device="cpu", feature_loss="downsample",
                      evaluate=False)
    gm = build_map(tiny_scene, cfg, progress=False)
    assert len(gm) > 0 and torch.isfinite(gm.features).all()


def test_scene_without_points_is_a_clear_error(tiny_scene):
    empty = dataclasses.replace(tiny_scene, points=np.zeros((0, 3)), colors=np.zeros((0, 3), np.uint8))
    with pytest.raises(MapError, match="no initial points"):
        build_map(empty, TrainConfig(iterations=2, device="cpu"), progress=False)


# ---------------------------------------------------------------------- densification


class _Out:
    def __init__(self, n, grad, radii):
        self.means2d = torch.zeros(n, 2, requires_grad=True)
        self.means2d.grad = grad
        self.visible = radii > 0
        self.radii = radii


def _params(scales, opac):
    n = len(scales)
    p = {
        "means": torch.zeros(n, 3), "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        "log_scales": torch.tensor(scales).log()[:, None].repeat(1, 3).float(),
        "opacity_logits": torch.logit(torch.tensor(opac)).float(), "sh": torch.zeros(n, 4, 3),
        "features": torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 64),
    }
    p = {k: torch.nn.Parameter(v) for k, v in p.items()}
    opt = torch.optim.Adam([{"params": [v], "lr": 1e-3, "name": k} for k, v in p.items()])
    # give every parameter an Adam state, as after a step
    sum(v.sum() for v in p.values()).backward()
    opt.step()
    return p, opt


def test_densify_clone_split_prune():
    # 0: small, high gradient -> clone; 1: large, high gradient -> split; 2: transparent -> pruned; 3: kept
    p, opt = _params([0.001, 0.05, 0.001, 0.001], [0.5, 0.5, 0.001, 0.5])
    cfg = DensifyConfig(refine_start=0, refine_stop=3, refine_every=1, reset_every=10 ** 6, max_gaussians=100)
    st = DensifyStrategy(cfg, scene_extent=1.0)
    grad = torch.tensor([[1e-3, 0.0], [1e-3, 0.0], [0.0, 0.0], [1e-6, 0.0]])
    out = _Out(4, grad, torch.tensor([3, 3, 3, 3]))
    st.step_post_backward(p, opt, out, step=1, width=2, height=2)
    assert p["means"].shape[0] == 4 + 1 + 2 - 1 - 1  # +clone +2 halves -split original -pruned
    f = p["features"][:, 0].round().tolist()
    assert sorted(f) == [0.0, 0.0, 1.0, 1.0, 3.0]  # clone of 0, two halves of 1, 3 kept, 2 gone
    halves = (p["features"][:, 0].round() == 1.0).nonzero()[:, 0]
    assert torch.allclose(p["log_scales"][halves].exp(), torch.tensor(0.05 / 1.6), rtol=1e-2)  # Adam moved it a hair
    for g in opt.param_groups:  # Adam moments follow the surgery
        st_ = opt.state[g["params"][0]]
        assert st_["exp_avg"].shape == g["params"][0].shape


def test_densify_respects_budget_and_reset():
    p, opt = _params([0.001] * 10, [0.5] * 10)
    cfg = DensifyConfig(refine_start=0, refine_stop=3, refine_every=1, reset_every=2, max_gaussians=12)
    st = DensifyStrategy(cfg, scene_extent=1.0)
    out = _Out(10, torch.full((10, 2), 1e-3), torch.full((10,), 3))
    st.step_post_backward(p, opt, out, step=1, width=2, height=2)
    assert p["means"].shape[0] <= 12
    n = p["means"].shape[0]
    out = _Out(n, torch.zeros(n, 2), torch.full((n,), 3))
    st.step_post_backward(p, opt, out, step=2, width=2, height=2)
    assert torch.sigmoid(p["opacity_logits"]).max() <= 0.0100001
