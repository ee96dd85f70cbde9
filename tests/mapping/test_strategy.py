"""3DGS densification (mapping/strategy.py) driven by the real rasterizer's screen-space
gradients: clone small, split large, prune transparent Gaussians, a growth budget, the
opacity reset, Adam moments that follow the surgery."""
import torch

from gsplatloc.mapping import DensifyConfig, DensifyStrategy
from gsplatloc.mapping.strategy import GROW_GRAD2D
from gsplatloc.render import rasterize

# a 128x64 camera at the origin looking down +z; Gaussians at depth 4 (1 px = 0.04 m)
W, H, F, Z = 128, 64, 100.0, 4.0
K = torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
VIEW = torch.eye(4)


def _params(us, scales, opac):
    """Gaussians at pixel columns ``us`` (row H/2), isotropic world ``scales``; feature
    channel 0 holds each one's index, to trace clones and halves."""
    n = len(us)
    means = torch.tensor([[(u - W / 2) * Z / F, 0.0, Z] for u in us])
    p = {
        "means": means, "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        "log_scales": torch.tensor(scales).log()[:, None].repeat(1, 3).float(),
        "opacity_logits": torch.logit(torch.tensor(opac)).float(), "sh": torch.zeros(n, 1, 3),
        "features": torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 8),
    }
    p = {k: torch.nn.Parameter(v) for k, v in p.items()}
    opt = torch.optim.Adam([{"params": [v], "lr": 1e-3, "name": k} for k, v in p.items()])
    sum(v.sum() for v in p.values()).backward()  # give every parameter an Adam state, as after a step
    opt.step()
    opt.zero_grad(set_to_none=True)
    return p, opt


def _train_step(p, opt, strategy, step, weight):
    """One step as the trainer takes it: render, keep means2d's gradient, backward, then
    the strategy. The loss is the weighted sum of the render: its x-ramp pulls every
    Gaussian it covers, a zero weight leaves a Gaussian's gradient exactly 0."""
    out = rasterize(p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["opacity_logits"]), p["sh"],
                    VIEW, K, W, H, features=p["features"], sh_degree=0)
    strategy.step_pre_backward(out)
    opt.zero_grad(set_to_none=True)
    (out.rgb * weight[..., None]).sum().backward()
    grad = out.means2d.grad.clone()
    msg = strategy.step_post_backward(p, opt, out, step=step, width=W, height=H)
    return grad, out, msg


def _ramp(until: int) -> torch.Tensor:
    w = torch.zeros(H, W)
    w[:, :until] = torch.arange(until, dtype=torch.float32) / W
    return w


def test_densify_clone_split_prune():
    # 0: small, pulled -> clone; 1: large, pulled -> split; 2: transparent -> pruned; 3: still -> kept
    p, opt = _params([16, 44, 80, 112], [0.02, 0.2, 0.02, 0.02], [0.5, 0.5, 0.001, 0.5])
    cfg = DensifyConfig(refine_start=0, refine_stop=3, refine_every=1, reset_every=10 ** 6, max_gaussians=100)
    st = DensifyStrategy(cfg, scene_extent=5.0)  # clone below 0.05 m, split above
    grad, out, msg = _train_step(p, opt, st, 1, _ramp(72))
    # the rasterizer's gradients are what the case needs: strong on 0 and 1, none on 3
    g_ndc = grad.norm(dim=-1) * W / 2
    assert out.visible[[0, 1, 3]].all()
    assert (g_ndc[:2] > 100 * GROW_GRAD2D).all() and g_ndc[3] == 0, g_ndc
    assert msg.startswith("refine: +1 clone, +1 split, -1 pruned -> 5"), msg
    assert p["means"].shape[0] == 4 + 1 + 2 - 1 - 1  # +clone +2 halves -split original -pruned
    f = p["features"][:, 0].round().tolist()
    assert sorted(f) == [0.0, 0.0, 1.0, 1.0, 3.0]  # clone of 0, two halves of 1, 3 kept, 2 gone
    halves = (p["features"][:, 0].round() == 1.0).nonzero()[:, 0]
    assert torch.allclose(p["log_scales"][halves].exp(), torch.tensor(0.2 / 1.6), rtol=1e-2)  # Adam moved it a hair
    # the halves are sampled inside the parent (within 4 sigma of its centre)
    assert ((p["means"][halves] - torch.tensor([(44 - W / 2) * Z / F, 0.0, Z])).abs() < 4 * 0.2).all()
    clones = (p["features"][:, 0].round() == 0.0).nonzero()[:, 0]
    assert torch.equal(p["means"][clones[0]], p["means"][clones[1]])  # a clone is an exact copy
    for g in opt.param_groups:  # Adam moments follow the surgery
        st_ = opt.state[g["params"][0]]
        assert st_["exp_avg"].shape == g["params"][0].shape
    # the next render works on the new set
    _train_step(p, opt, st, 2, _ramp(72))


def test_densify_respects_budget_and_reset():
    p, opt = _params(list(range(8, 128, 12)), [0.02] * 10, [0.5] * 10)
    cfg = DensifyConfig(refine_start=0, refine_stop=3, refine_every=1, reset_every=2, max_gaussians=12)
    st = DensifyStrategy(cfg, scene_extent=5.0)
    grad, _, msg = _train_step(p, opt, st, 1, _ramp(W))
    assert ((grad.norm(dim=-1) * W / 2) > GROW_GRAD2D).all()  # all ten want to grow ...
    # ... the budget rises linearly over the window: 10 + (12 - 10) x 1/2 at step 1
    assert p["means"].shape[0] == 11, msg
    assert "opacity reset" not in msg
    _, _, msg = _train_step(p, opt, st, 2, _ramp(W))
    assert p["means"].shape[0] == 12, msg  # the whole budget at the window's last refinement
    assert "opacity reset" in msg
    assert torch.sigmoid(p["opacity_logits"]).max() <= 0.0100001
    _, _, msg = _train_step(p, opt, st, 3, _ramp(W))
    assert msg is None and p["means"].shape[0] == 12  # refine_stop: no more changes
