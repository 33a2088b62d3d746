"""The trainable state of 3DGS training: the schedule (:class:`TrainConfig`, in
:mod:`.config`) and :class:`GaussianModel`, the Gaussians as leaf tensors with their Adam
optimizer, densification (clone, split, prune) and opacity resets. The loop
that drives them, checkpoints and evaluation are in :mod:`.trainer`."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ..gaussians.render.projection import quat_to_rotmat
from ..gaussians.tensors import GaussianTensors
from .config import TrainConfig

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")


def log_linear_lr(step: int, lr_init: float, lr_final: float, max_steps: int) -> float:
    """Learning rate decayed log-linearly from ``lr_init`` (step 0) to ``lr_final`` (``max_steps``), as 3DGS's positions."""
    t = min(max(step / max(max_steps, 1), 0.0), 1.0)
    return math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)


def sh_degree_at(iteration: int, cfg: TrainConfig, max_degree: int) -> int:
    """The SH degree rendered at ``iteration`` (from 1): raised every ``sh_increase_every``, from ``initial_sh_degree``."""
    raised = (iteration - 1) // max(cfg.sh_increase_every, 1)
    return min(max_degree, max(cfg.initial_sh_degree, raised, 0))


class GaussianModel:
    """Trainable Gaussians (leaf tensors) with their Adam optimizer and the
    densification statistics."""

    def __init__(self, g: GaussianTensors, cfg: TrainConfig, extent: float) -> None:
        self.cfg, self.extent = cfg, extent
        self.max_degree = min(cfg.sh_degree, g.sh_degree)
        k = (self.max_degree + 1) ** 2
        sh = g.sh[:, :k].float()
        tensors = {
            "means": g.means.float(), "quats": g.quats.float(), "log_scales": g.log_scales.float(),
            "opacity_logits": g.opacity_logits.float(), "sh_dc": sh[:, :1].contiguous(),
            "sh_rest": sh[:, 1:].contiguous(),
        }
        self.params = {k_: torch.nn.Parameter(v.detach().clone().contiguous()) for k_, v in tensors.items()}
        #: dynamic instance of each Gaussian (-1 static), None for static scenes
        self.instance_ids = None if g.instance_ids is None else g.instance_ids.detach().clone().long()
        lrs = {"means": cfg.lr_means_init * extent, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
               "opacity_logits": cfg.lr_opacity, "sh_dc": cfg.lr_sh_dc, "sh_rest": cfg.lr_sh_rest}
        # fused: one pass over each tensor (torch's CPU default runs ~10 ops, each a full pass with a temporary):
        # Adam of 100k Gaussians 40 -> 4 ms a step, the same parameters to float32 round-off (tests/recon/test_optimizer.py)
        self.opt = torch.optim.Adam([{"params": [self.params[n]], "lr": lrs[n], "name": n} for n in PARAM_NAMES],
                                    lr=0.0, eps=1e-15, fused=True)
        self.reset_stats()

    @property
    def n(self) -> int:
        return int(self.params["means"].shape[0])

    def reset_stats(self) -> None:
        self.grad_accum = torch.zeros(self.n)
        self.denom = torch.zeros(self.n)
        self.max_radii = torch.zeros(self.n)

    def gaussians(self) -> GaussianTensors:
        p = self.params
        return GaussianTensors(p["means"], p["quats"], p["log_scales"], p["opacity_logits"],
                               torch.cat([p["sh_dc"], p["sh_rest"]], dim=1), instance_ids=self.instance_ids)

    # ---------------------------------------------------------------- optimizer surgery
    def _replace(self, new: dict[str, torch.Tensor], state_fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
        for group in self.opt.param_groups:
            name = group["name"]
            old = group["params"][0]
            param = torch.nn.Parameter(new[name].contiguous())
            st = self.opt.state.pop(old, None)
            if st:
                st["exp_avg"] = state_fn(st["exp_avg"])
                st["exp_avg_sq"] = state_fn(st["exp_avg_sq"])
                self.opt.state[param] = st
            group["params"][0] = param
            self.params[name] = param

    def append(self, extra: dict[str, torch.Tensor], extra_ids: torch.Tensor | None = None) -> None:
        n_new = extra["means"].shape[0]
        if self.instance_ids is not None:
            ids = extra_ids if extra_ids is not None else torch.full((n_new,), -1, dtype=torch.int64)
            self.instance_ids = torch.cat([self.instance_ids, ids])
        new = {k: torch.cat([self.params[k].detach(), extra[k]]) for k in PARAM_NAMES}
        self._replace(new, lambda s: torch.cat([s, torch.zeros((n_new, *s.shape[1:]), dtype=s.dtype)]))
        pad = torch.zeros(n_new)
        self.grad_accum = torch.cat([self.grad_accum, pad])
        self.denom = torch.cat([self.denom, pad])
        self.max_radii = torch.cat([self.max_radii, pad])

    def keep(self, mask: torch.Tensor) -> None:
        new = {k: self.params[k].detach()[mask] for k in PARAM_NAMES}
        self._replace(new, lambda s: s[mask])
        if self.instance_ids is not None:
            self.instance_ids = self.instance_ids[mask]
        self.grad_accum, self.denom, self.max_radii = self.grad_accum[mask], self.denom[mask], self.max_radii[mask]

    # ---------------------------------------------------------------- densification
    def add_stats(self, meta: dict, width: int, height: int) -> None:
        m2d = meta["means2d"]
        if m2d.grad is None:
            return
        vis = meta["visible"]
        # INRIA thresholds the gradient in NDC units: d/d ndc = d/d pixel * size / 2.
        g = m2d.grad[vis] * torch.tensor([0.5 * width, 0.5 * height])
        self.grad_accum[vis] += g.norm(dim=-1)
        self.denom[vis] += 1
        self.max_radii[vis] = torch.maximum(self.max_radii[vis], meta["radii"][vis].float())

    def world_max_scale(self, axis_factors: torch.Tensor | None = None) -> torch.Tensor:
        """Largest world-space standard deviation of each Gaussian; with
        ``axis_factors`` (N, 3) the Gaussians live in frames whose unit axes
        have those world lengths (column norms of diag(f) R diag(s))."""
        scales = torch.exp(self.params["log_scales"].detach())
        if axis_factors is None:
            return scales.max(dim=1).values
        rot = quat_to_rotmat(self.params["quats"].detach())
        return (axis_factors[:, :, None] * rot * scales[:, None, :]).norm(dim=1).max(dim=1).values

    def densify_and_prune(self, gen: torch.Generator, screen_limit: float | None,
                          axis_factors: torch.Tensor | None = None) -> None:
        cfg = self.cfg
        grads = torch.nan_to_num(self.grad_accum / self.denom.clamp_min(1))
        grads[self.denom == 0] = 0
        scales = torch.exp(self.params["log_scales"].detach())
        max_scale = self.world_max_scale(axis_factors)
        high = grads >= cfg.densify_grad_threshold
        room = max(cfg.max_gaussians - self.n, 0)
        clone = high & (max_scale <= cfg.percent_dense * self.extent)
        split = high & (max_scale > cfg.percent_dense * self.extent)
        # Respect the Gaussian budget: keep the strongest candidates.
        n_c, n_s = int(clone.sum()), int(split.sum())
        if n_c + n_s > room:
            cand = torch.nonzero(clone | split)[:, 0]
            top = cand[torch.argsort(grads[cand], descending=True, stable=True)[:room]]
            sel = torch.zeros_like(clone)
            sel[top] = True
            clone, split = clone & sel, split & sel
        p = {k: v.detach() for k, v in self.params.items()}
        extra_clone = {k: p[k][clone] for k in PARAM_NAMES}
        # Split: two samples from each large Gaussian, scales shrunk by 1.6.
        idx = torch.nonzero(split)[:, 0]
        stds = scales[idx].repeat(2, 1)
        samples = torch.randn(stds.shape, generator=gen) * stds
        rots = quat_to_rotmat(p["quats"][idx]).repeat(2, 1, 1)
        extra_split = {k: p[k][idx].repeat(2, *([1] * (p[k].dim() - 1))) for k in PARAM_NAMES}
        extra_split["means"] = (rots @ samples[:, :, None])[:, :, 0] + p["means"][idx].repeat(2, 1)
        extra_split["log_scales"] = torch.log(scales[idx].repeat(2, 1) / 1.6)
        n_before = self.n
        extra_ids = None
        if self.instance_ids is not None:
            extra_ids = torch.cat([self.instance_ids[clone], self.instance_ids[idx].repeat(2)])
        self.append({k: torch.cat([extra_clone[k], extra_split[k]]) for k in PARAM_NAMES}, extra_ids)
        prune = torch.zeros(self.n, dtype=torch.bool)
        prune[:n_before] = split
        opac = torch.sigmoid(self.params["opacity_logits"].detach())
        prune |= opac < cfg.min_opacity
        if screen_limit is not None:
            if axis_factors is not None:
                axis_factors = torch.cat([axis_factors, axis_factors[clone], axis_factors[idx].repeat(2, 1)])
            big_world = self.world_max_scale(axis_factors) > 0.1 * self.extent
            prune |= (self.max_radii > screen_limit) | big_world
        if bool(prune.all()):  # never prune everything
            prune[torch.argmax(opac)] = False
        self.keep(~prune)
        self.reset_stats()

    def reset_opacity(self) -> None:
        cur = self.params["opacity_logits"].detach()
        capped = torch.minimum(cur, torch.logit(torch.tensor(0.01)))
        for group in self.opt.param_groups:
            if group["name"] == "opacity_logits":
                old = group["params"][0]
                param = torch.nn.Parameter(capped.clone())
                st = self.opt.state.pop(old, None)
                if st:
                    st["exp_avg"] = torch.zeros_like(st["exp_avg"])
                    st["exp_avg_sq"] = torch.zeros_like(st["exp_avg_sq"])
                    self.opt.state[param] = st
                group["params"][0] = param
                self.params["opacity_logits"] = param
