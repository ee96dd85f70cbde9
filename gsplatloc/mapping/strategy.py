"""3DGS adaptive density control as a separate strategy object (gsplat's style).

Every ``refine_every`` steps between ``refine_start`` and ``refine_stop``: Gaussians
whose average view-space positional gradient (in NDC units, as the original 3DGS
measures it) exceeds :data:`GROW_GRAD2D` are cloned when small (max scale <=
:data:`GROW_SCALE3D` x scene extent) or split in two when large; Gaussians with opacity
below :data:`PRUNE_OPACITY`, or too large in the world / on screen, are pruned. Every
``reset_every`` steps opacities are clamped to :data:`RESET_OPACITY`. Growth is bounded
by a budget that rises linearly from the initial count to ``max_gaussians`` over the
refinement window (the strongest gradients are densified first). The optimiser's Adam
moments follow every change (new Gaussians start with zero moments).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Optional

import torch

from ..geometry import quat_to_rotmat_torch
from ..util.config import check_config

#: average view-space gradient (NDC units) above which a Gaussian is densified
GROW_GRAD2D = 0.0002
#: x scene extent: densified Gaussians up to this max scale are cloned, larger ones split
GROW_SCALE3D = 0.01
#: Gaussians less opaque than this are pruned
PRUNE_OPACITY = 0.005
#: x scene extent: after the first opacity reset, Gaussians larger than this are pruned
PRUNE_SCALE3D = 0.1
#: screen radius / max(W, H): after the first opacity reset, larger Gaussians are pruned
PRUNE_SCALE2D = 0.15
#: the opacity reset clamps every opacity to this
RESET_OPACITY = 0.01


@dataclass
class DensifyConfig:
    """The densification schedule (steps) and budget."""

    refine_start: int = 500
    """Densification starts after this step."""
    refine_stop: int = 15_000
    """Densification stops at this step."""
    refine_every: int = 100
    """Steps between densifications."""
    reset_every: int = 3_000
    """Steps between opacity resets."""
    max_gaussians: int = 200_000
    """Gaussian budget, reached at the end of the refinement window."""

    @staticmethod
    def for_iterations(iterations: int, max_gaussians: int = 200_000) -> "DensifyConfig":
        """The 3DGS schedule (defined for 30k steps) compressed to ``iterations`` steps.

        The paper's 15k steps keep 3DGS's own numbers up to the stop at 50%; short CPU
        runs densify from 10% to 60% of the run and reset opacity once at 35%."""
        if iterations >= 10_000:
            return DensifyConfig(refine_stop=iterations // 2, max_gaussians=max_gaussians)
        start = max(50, iterations // 10)
        stop = max(start + 1, int(iterations * 0.6))
        every = max(25, min(100, iterations // 30))
        reset = int(iterations * 0.35) if iterations >= 1000 else 10 ** 9
        return DensifyConfig(refine_start=start, refine_stop=stop, refine_every=every, reset_every=reset,
                             max_gaussians=max_gaussians)

    def __post_init__(self) -> None:
        check_config(self, integers=("refine_start", "refine_stop", "refine_every", "reset_every", "max_gaussians"),
                     positive=("refine_every", "reset_every", "max_gaussians"),
                     nonnegative=("refine_start", "refine_stop"))

    def to_dict(self) -> dict:
        return asdict(self)


class DensifyStrategy:
    """Owns the running gradient statistics; edits parameters and optimiser in place.

    ``params`` is a dict of leaf tensors (means [N,3], quats [N,4], log_scales [N,3],
    opacity_logits [N], sh [N,K,3], features [N,D]); ``optimizer`` a torch optimizer
    with one param group per tensor, each group named by ``group["name"]``.
    """

    def __init__(self, config: DensifyConfig, scene_extent: float, generator: Optional[torch.Generator] = None):
        self.cfg = config
        self.extent = float(scene_extent)
        # a CPU generator for the split samples: the trainer's own, which its checkpoints
        # save, so that a resumed run splits exactly as an uninterrupted one
        self.generator = generator
        self.grad_accum: Optional[torch.Tensor] = None  # [N]
        self.count: Optional[torch.Tensor] = None  # [N]
        self.max_radii: Optional[torch.Tensor] = None  # [N]
        self.n_start: Optional[int] = None  # Gaussian count at the first refinement

    def state_dict(self) -> dict:
        return {"grad_accum": self.grad_accum, "count": self.count, "max_radii": self.max_radii,
                "n_start": self.n_start}

    def load_state_dict(self, state: dict) -> None:
        self.grad_accum, self.count, self.max_radii = state["grad_accum"], state["count"], state["max_radii"]
        self.n_start = state.get("n_start")

    # ------------------------------------------------------------------ per step
    def step_pre_backward(self, out) -> None:
        """Keep the view-space means' gradient (call before ``loss.backward()``)."""
        if out.means2d.requires_grad:
            out.means2d.retain_grad()

    def step_post_backward(self, params: dict, optimizer: torch.optim.Optimizer, out, step: int,
                           width: int, height: int) -> Optional[str]:
        """Accumulate statistics; refine / reset on schedule. Returns a short log line or None."""
        cfg = self.cfg
        n = params["means"].shape[0]
        if step >= cfg.refine_stop:
            return None
        if self.grad_accum is None or self.grad_accum.shape[0] != n:
            dev = params["means"].device
            self.grad_accum = torch.zeros(n, device=dev)
            self.count = torch.zeros(n, device=dev)
            self.max_radii = torch.zeros(n, device=dev)
        g = out.means2d.grad
        if g is not None:
            vis = out.visible
            g = g[vis] * g.new_tensor([width / 2.0, height / 2.0])  # pixel -> NDC units
            self.grad_accum[vis] += g.norm(dim=-1)
            self.count[vis] += 1
            self.max_radii[vis] = torch.maximum(self.max_radii[vis], out.radii[vis].float() / max(width, height))
        msg = None
        if step > cfg.refine_start and step % cfg.refine_every == 0:
            msg = self._refine(params, optimizer, step)
        if step > 0 and step % cfg.reset_every == 0:
            self._reset_opacity(params, optimizer)
            msg = (msg or "") + " opacity reset"
        return msg

    # ------------------------------------------------------------------ operations
    @torch.no_grad()
    def _refine(self, params: dict, optimizer, step: int) -> str:
        cfg = self.cfg
        n = params["means"].shape[0]
        avg = self.grad_accum / self.count.clamp_min(1)
        high = avg > GROW_GRAD2D
        max_scale = params["log_scales"].exp().max(dim=-1).values
        small = max_scale <= GROW_SCALE3D * self.extent
        clone = high & small
        split = high & ~small
        # the Gaussian budget grows linearly over the refinement window, so growth keeps
        # pace with convergence instead of exhausting ``max_gaussians`` in the first steps
        if self.n_start is None:
            self.n_start = n
        frac = min(1.0, (step - cfg.refine_start) / max(cfg.refine_stop - cfg.refine_start - cfg.refine_every, 1))
        budget = self.n_start + (cfg.max_gaussians - self.n_start) * frac
        room = int(min(cfg.max_gaussians, budget)) - n
        if room <= 0:
            clone[:] = False
            split[:] = False
        else:  # keep the strongest candidates within the budget (a split adds one)
            cand = (clone | split).nonzero()[:, 0]
            if cand.numel() > room:
                chosen = torch.zeros_like(clone)
                chosen[cand[avg[cand].topk(room).indices]] = True
                clone &= chosen
                split &= chosen
        n_clone, n_split = int(clone.sum()), int(split.sum())

        # prune (decided on the current set): transparent, or after the first opacity
        # reset, huge in the world or on screen
        prune = torch.sigmoid(params["opacity_logits"]) < PRUNE_OPACITY
        if step > cfg.reset_every:
            prune |= max_scale > PRUNE_SCALE3D * self.extent
            prune |= self.max_radii > PRUNE_SCALE2D
        prune &= ~clone  # a Gaussian being cloned is wanted where it is

        new = {}
        if n_clone:  # an exact copy (its Adam moments start at zero)
            new = {k: v[clone] for k, v in params.items()}
        if n_split:  # two samples from the Gaussian with scales / 1.6 replace it
            scales = params["log_scales"][split].exp()
            R = quat_to_rotmat_torch(params["quats"][split])
            halves = {k: v[split].repeat(2, *([1] * (v.ndim - 1))) for k, v in params.items()}
            noise = torch.randn(2 * n_split, 3, generator=self.generator).to(scales) * scales.repeat(2, 1)
            halves["means"] = halves["means"] + (R.repeat(2, 1, 1) @ noise[..., None])[..., 0]
            halves["log_scales"] = (scales.repeat(2, 1) / 1.6).log()
            new = {k: torch.cat([new[k], halves[k]]) if new else halves[k] for k in params}
        if new:
            self._append(params, optimizer, new)
        remove = split | prune
        n_remove = int(remove.sum())
        if n_remove:
            keep = torch.ones(params["means"].shape[0], dtype=torch.bool, device=remove.device)
            keep[:n] = ~remove
            self._keep(params, optimizer, keep)
        self.grad_accum = None  # restart statistics for the new set
        return f"refine: +{n_clone} clone, +{n_split} split, -{int(prune.sum())} pruned -> {params['means'].shape[0]}"

    @torch.no_grad()
    def _reset_opacity(self, params: dict, optimizer) -> None:
        cap = math.log(RESET_OPACITY / (1 - RESET_OPACITY))
        p = params["opacity_logits"]
        p.data.clamp_(max=cap)
        st = optimizer.state.get(p)
        if st:
            st["exp_avg"].zero_()
            st["exp_avg_sq"].zero_()

    # ------------------------------------------------------------------ parameter surgery
    @staticmethod
    def _replace(params: dict, optimizer, name: str, new_value: torch.Tensor, state_fn) -> None:
        old = params[name]
        new = torch.nn.Parameter(new_value.detach().contiguous(), requires_grad=old.requires_grad)
        for group in optimizer.param_groups:
            if group["name"] == name:
                group["params"] = [new]
                st = optimizer.state.pop(old, None)
                if st:
                    optimizer.state[new] = {k: (state_fn(v) if torch.is_tensor(v) and v.shape == old.shape else v)
                                            for k, v in st.items()}
        params[name] = new

    def _append(self, params: dict, optimizer, new: dict) -> None:
        for k, v in new.items():
            m = v.shape[0]
            self._replace(params, optimizer, k, torch.cat([params[k].data, v]),
                          lambda s, m=m: torch.cat([s, torch.zeros((m,) + s.shape[1:], dtype=s.dtype, device=s.device)]))

    def _keep(self, params: dict, optimizer, keep: torch.Tensor) -> None:
        for k in list(params):
            self._replace(params, optimizer, k, params[k].data[keep], lambda s: s[keep])
