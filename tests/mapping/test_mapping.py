"""Feature-3DGS training on the generated room: quality rises, checkpoints resume,
densification does what 3DGS does."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from gsplatloc.errors import MapError
from gsplatloc.mapping import DensifyConfig, GaussianMap, TrainConfig, build_map
from gsplatloc.mapping.build import evaluate_views, initial_map
from gsplatloc.mapping.config import LEARNING_RATES, MAX_INIT_POINTS
from gsplatloc.mapping.targets import attach_sparse_depth, prepare_views, scene_extent, sparse_depth_targets
from gsplatloc.mapping.trainer import Trainer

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


def test_features_distil_from_zero(tiny_scene, monkeypatch):
    """From zero descriptors, training makes rendered features approach the XFeat maps."""
    monkeypatch.setitem(LEARNING_RATES, "features", 2e-2)
    cfg = TrainConfig(iterations=80, render_side=128, feature_side=128, device="cpu", evaluate=False).resolved()
    views = prepare_views(tiny_scene.mapping, cfg, progress=False)
    gm = initial_map(tiny_scene, cfg, views, np.random.default_rng(0))
    gm.features.zero_()
    tr = Trainer(gm, views, cfg, scene_extent(tiny_scene.mapping))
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
    # rendered at a few mapping views, the sampled descriptors are closer to those views'
    # XFeat maps than zero descriptors (cosine 0) and than the same descriptors shuffled
    # over the Gaussians (right vectors, wrong points)
    few = views[::6]

    def rendered_cosine(features: torch.Tensor) -> float:
        m = GaussianMap(**{**gm.tensors(), "features": features}, meta=dict(gm.meta))
        return evaluate_views(Trainer(m, few, cfg, scene_extent(room_scene.mapping)), few)["feature_cosine"]

    shuffled = gm.features[torch.randperm(len(gm), generator=torch.Generator().manual_seed(0))]
    sampled, zero = rendered_cosine(gm.features.clone()), rendered_cosine(torch.zeros_like(gm.features))
    other = rendered_cosine(shuffled)
    assert zero == pytest.approx(0.0, abs=1e-6)
    assert sampled > 0.5 and sampled > other + 0.2, (sampled, zero, other)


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


def _refines(log: list) -> list[tuple[int, str]]:
    return [(e["step"], e["event"]) for e in log if e["event"].startswith("refine")]


def test_interrupted_training_resumes_to_the_same_map(tiny_scene, tmp_path, monkeypatch):
    """Ctrl-C after two densification rounds (steps 6 and 12, clones and splits), resume:
    two more rounds run and every tensor, the Gaussian count included, equals the
    uninterrupted run's with the same seed."""
    dens = DensifyConfig(refine_start=2, refine_stop=30, refine_every=6, reset_every=10 ** 6, max_gaussians=8000)
    cfg = TrainConfig(iterations=26, render_side=128, feature_side=128, device="cpu", evaluate=False, densify=dens)
    ref = build_map(tiny_scene, cfg, out=tmp_path / "ref", progress=False)
    n_init = min(len(tiny_scene.points), MAX_INIT_POINTS)

    real_step = _interrupt_at(monkeypatch, 13)
    with pytest.raises(KeyboardInterrupt):
        build_map(tiny_scene, cfg, out=tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    assert not (tmp_path / "run" / "map.ply").exists()  # no half map
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["step"] == 13
    # densification has run (and grown the map) before the interruption
    before = _refines(state["log"])
    assert [s for s, _ in before] == [7, 13], before  # logged after the step: refines at steps 6 and 12
    n_ckpt = state["params"]["means"].shape[0]
    assert n_ckpt > n_init, (n_ckpt, n_init)
    assert any("split" in e and not e.startswith("refine: +0 clone, +0 split") for _, e in before), before
    monkeypatch.setattr(Trainer, "train_step", real_step)
    resumed = build_map(tiny_scene, cfg, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    assert len(resumed) == len(ref) != n_ckpt  # and again after it
    for k, v in ref.tensors().items():
        assert v.shape == resumed.tensors()[k].shape, k
        assert torch.allclose(v, resumed.tensors()[k], atol=1e-5), k
    GaussianMap.load(tmp_path / "run")


def test_checkpoint_with_other_settings_is_not_resumed(tiny_scene, tmp_path, monkeypatch):
    cfg = TrainConfig(iterations=10, render_side=128, feature_side=128, device="cpu", evaluate=False)
    real_step = _interrupt_at(monkeypatch, 6)
    with pytest.raises(KeyboardInterrupt):
        build_map(tiny_scene, cfg, out=tmp_path / "m", progress=False)
    monkeypatch.setattr(Trainer, "train_step", real_step)
    other = dataclasses.replace(cfg, seed=5)
    steps = []
    monkeypatch.setattr(Trainer, "train_step", lambda self: (steps.append(self.step), real_step(self))[1])
    build_map(tiny_scene, other, out=tmp_path / "m", progress=False)
    assert steps[0] == 0  # started afresh


def test_scene_without_points_is_a_clear_error(tiny_scene):
    empty = dataclasses.replace(tiny_scene, points=np.zeros((0, 3)), colors=np.zeros((0, 3), np.uint8))
    with pytest.raises(MapError, match="no initial points"):
        build_map(empty, TrainConfig(iterations=2, device="cpu"), progress=False)


def test_sparse_depth_targets_keep_the_nearest_points(tiny_scene):
    """A view's depth targets: the points it sees, minus those hidden behind a nearer
    point of the same cell."""
    cfg = TrainConfig(render_side=128, feature_side=128, device="cpu").resolved()
    view = prepare_views(tiny_scene.mapping[:1], cfg, progress=False)[0]
    H, W = view.image_u8.shape[:2]
    vm, K = view.viewmat.double().numpy(), view.K.double().numpy()
    Rt, t = vm[:3, :3].T, vm[:3, 3]
    # camera-frame points: two on one pixel ray (2 and 4 units), one elsewhere, one behind
    rays = np.array([[(10.5 - K[0, 2]) / K[0, 0], (20.5 - K[1, 2]) / K[1, 1], 1.0],
                     [(60.5 - K[0, 2]) / K[0, 0], (50.5 - K[1, 2]) / K[1, 1], 1.0]])
    cam = np.array([rays[0] * 2.0, rays[0] * 4.0, rays[1] * 3.0, [0, 0, -1.0]])
    world = (cam - t) @ Rt.T
    pix, depth = sparse_depth_targets(world, view, cell=4)
    assert sorted(zip(pix.tolist(), np.round(depth.numpy(), 4).tolist())) == [(20 * W + 10, 2.0), (50 * W + 60, 3.0)]


def test_sparse_depth_supervision_pulls_rendered_depth_to_the_points(tiny_scene):
    """Training with the points' depths as targets leaves the rendered depth closer to
    them than training without (same seed, same steps)."""
    errs = {}
    for w in (0.0, 1.0):
        cfg = TrainConfig(iterations=60, render_side=128, feature_side=128, device="cpu", evaluate=False,
                          feature_weight=0.0, sparse_depth_weight=w, landmarks=False).resolved()
        views = prepare_views(tiny_scene.mapping, cfg, progress=False)
        attach_sparse_depth(views, tiny_scene.points)
        gm = initial_map(tiny_scene, cfg, views, np.random.default_rng(0))
        tr = Trainer(gm, views, cfg, scene_extent(tiny_scene.mapping))
        while tr.step < cfg.iterations:
            tr.train_step()
        e = []
        with torch.no_grad():
            for v in views:
                out = tr.render(v, features=False)
                d = out.depth.reshape(-1)[v.sparse_pix]
                e.append(((d - v.sparse_depth).abs() / v.sparse_depth).numpy())
        errs[w] = float(np.median(np.concatenate(e)))
    assert errs[1.0] < 0.8 * errs[0.0], errs


def _exposed_views(scene, cfg, gains):
    """Mapping views whose images are darkened / brightened by a known gain per view."""
    views = prepare_views(scene.mapping, cfg, progress=False)
    for v, g in zip(views, gains):
        v.image_u8 = (v.image_u8.float() * g).round().clamp(0, 255).to(torch.uint8)
    return views


def test_exposure_model_recovers_per_view_gains(tiny_scene):
    """Mapping images with known gains (0.7-1.15): the learned per-view gains follow them
    (relative to their mean; the map keeps the mean), and the held-out views' aligned PSNR
    is higher than training without the model on the same images (same seed and steps;
    measured 25.6 vs 25.0 dB)."""
    gains = np.array([0.7, 1.15, 0.85, 1.0, 0.75, 1.1])
    result = {}
    for exposure in (False, True):
        cfg = TrainConfig(iterations=300, render_side=128, feature_side=128, device="cpu", evaluate=False,
                          feature_weight=0.0, sparse_depth_weight=0.0, landmarks=False, exposure=exposure).resolved()
        views = _exposed_views(tiny_scene, cfg, gains)
        tr = Trainer(initial_map(tiny_scene, cfg, views, np.random.default_rng(0)), views, cfg,
                     scene_extent(tiny_scene.mapping))
        while tr.step < cfg.iterations:
            tr.train_step()
        qviews = prepare_views(tiny_scene.queries, cfg, progress=False)
        result[exposure] = (evaluate_views(tr, qviews)["psnr_aligned"], tr.exposure_table())
    table = result[True][1]
    assert np.abs(result[False][1]).max() == 0.0  # off: no model
    assert np.allclose(table.mean(0), 0.0, atol=1e-6)  # held at zero mean over the views
    learned = table[:, 0].mean(1)  # mean log-gain over the channels
    truth = np.log(gains) - np.log(gains).mean()
    assert np.corrcoef(learned, truth)[0, 1] > 0.95, (learned, truth)
    assert np.abs(learned - truth).max() < 0.1, (learned, truth)
    assert result[True][0] > result[False][0] + 0.3, (result[True][0], result[False][0])


def test_interrupted_training_with_exposure_resumes_to_the_same_map(tiny_scene, tmp_path, monkeypatch):
    """The per-view gains and their optimiser state travel in the checkpoint."""
    cfg = TrainConfig(iterations=12, render_side=128, feature_side=128, device="cpu", evaluate=False,
                      landmarks=False, exposure=True)
    ref = build_map(tiny_scene, cfg, out=tmp_path / "ref", progress=False)
    real_step = _interrupt_at(monkeypatch, 7)
    with pytest.raises(KeyboardInterrupt):
        build_map(tiny_scene, cfg, out=tmp_path / "run", progress=False)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert len(state["exposure"]) == len(tiny_scene.mapping) and state["exposure_optimizer"] is not None
    assert any(float(e.abs().max()) > 0 for e in state["exposure"])
    monkeypatch.setattr(Trainer, "train_step", real_step)
    resumed = build_map(tiny_scene, cfg, out=tmp_path / "run", progress=False)
    for k, v in ref.tensors().items():
        assert torch.allclose(v, resumed.tensors()[k], atol=1e-5), k


def _train_tiny(scene, **overrides):
    """150 RGB-only steps at 128 px on ``scene`` with TrainConfig ``overrides``; returns the
    trainer and the prepared held-out views. Without an override the opacity term is off."""
    base = dict(iterations=150, render_side=128, feature_side=128, device="cpu", evaluate=False,
                feature_weight=0.0, landmarks=False, opaque_weight=0.0)
    cfg = TrainConfig(**{**base, **overrides}).resolved()
    views = prepare_views(scene.mapping, cfg, progress=False)
    tr = Trainer(initial_map(scene, cfg, views, np.random.default_rng(0)), views, cfg, scene_extent(scene.mapping))
    while tr.step < cfg.iterations:
        tr.train_step()
    return tr, prepare_views(scene.queries, cfg, progress=False)


def test_opaque_term_makes_the_surfaces_opaque(tiny_scene):
    """With the L1 term on (1 - alpha), the same steps leave more of the held-out views'
    pixels behind an opaque surface (rendered alpha >= 0.95, where landmarks are lifted)
    at a held-out PSNR close to training without it."""
    result = {}
    for w in (0.0, 0.2):
        tr, held_out = _train_tiny(tiny_scene, opaque_weight=w)
        with torch.no_grad():
            alphas = torch.cat([tr.render(v, features=False).alpha.flatten() for v in held_out])
        result[w] = (float((alphas >= 0.95).float().mean()), evaluate_views(tr, held_out)["psnr"])
    # share >= 0.95 / PSNR, seed 0: off 0.19 / 24.94 dB, on 0.89 / 24.55 dB
    assert result[0.2][0] > result[0.0][0] + 0.3, result
    assert result[0.2][1] > result[0.0][1] - 1.0, result
