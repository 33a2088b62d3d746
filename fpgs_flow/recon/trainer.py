"""3DGS trainer following the INRIA recipe on :func:`render`.

Adam with the usual per-parameter learning rates (positions decayed
exponentially and scaled by the scene extent), loss (1 - 0.2) L1 + 0.2 D-SSIM,
SH degree raised every ``sh_increase_every`` iterations, densification
(clone small / split large Gaussians with a high view-space positional
gradient, prune transparent or huge ones) and periodic opacity resets. One
seeded generator drives view order and split sampling, so a run is a pure
function of its inputs. Checkpoints go into the Gaussian store itself (the
rows) plus ``<store>.trainer_state.pt`` beside it (optimizer moments,
densification statistics, RNG state, iteration); :func:`train` resumes from
such a checkpoint and reproduces the uninterrupted run exactly.

Deliberate differences from INRIA: iteration counts are parameters (the CPU
defaults are short); gradients of clamped alphas (> 0.99) are zero.

4D scenes (:mod:`fpgs_flow.dynamic`) reuse this trainer through a
:class:`TrainHook`: it supplies the per-view instance transforms, an optional
regulariser and its own optimizer step; ``instance_ids`` follow every
Gaussian through densification. A hook may also give ``axis_factors``: the
world length of one unit along each axis of every Gaussian's frame (box size
for instance Gaussians in unit cubes, 1 for static ones); densification then
compares world-space scales, and position steps are divided by the factors so
the position learning rate stays in world units.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from ..gaussians.render import render
from ..gaussians.render.projection import quat_to_rotmat
from ..gaussians.store import GaussianStore, GaussianTensors
from ..oserrors import torch_save, writing
from .losses import photometric_loss, psnr
from .views import View

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")
STATE_SUFFIX = ".trainer_state.pt"


def state_path_for(store_path: str | Path) -> Path:
    """Where the trainer state of a checkpoint store lives (beside it)."""
    p = Path(store_path)
    return p.with_name(p.name + STATE_SUFFIX)


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # bounds only: library callers may pass numpy numbers (the stages' params are strict)
    iterations: int = Field(3000, ge=1)
    seed: int = Field(0, ge=0)
    sh_degree: int = Field(3, ge=0, le=3)
    sh_increase_every: int = Field(1000, ge=0)
    lambda_dssim: float = Field(0.2, ge=0, le=1)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Learning rates (INRIA defaults); positions are scaled by the scene extent.
    lr_means_init: float = Field(1.6e-4, gt=0)
    lr_means_final: float = Field(1.6e-6, gt=0)
    lr_sh_dc: float = Field(2.5e-3, ge=0)
    lr_sh_rest: float = Field(2.5e-3 / 20, ge=0)
    lr_opacity: float = Field(0.05, ge=0)
    lr_scales: float = Field(5e-3, ge=0)
    lr_quats: float = Field(1e-3, ge=0)
    # Densification (INRIA defaults, in iterations).
    densify_from: int = Field(500, ge=0)
    densify_until: int = Field(15000, ge=0)
    densify_every: int = Field(100, ge=1)
    densify_grad_threshold: float = Field(2e-4, gt=0)
    percent_dense: float = Field(0.01, gt=0, le=1)
    opacity_reset_every: int = Field(3000, ge=0)
    min_opacity: float = Field(0.005, ge=0, le=1)
    max_screen_size: float = Field(20.0, gt=0)
    max_gaussians: int = Field(2_000_000, ge=1)
    # Checkpoints (0 = only at the end).
    checkpoint_every: int = Field(500, ge=0)
    # Stop early (with a checkpoint) after this many seconds; 0 = no limit.
    time_budget_s: float = Field(0.0, ge=0)
    # Fine-tuning Gaussians trained elsewhere (a block from a global prior):
    # the iterations they already had, so the position learning rate carries
    # on the decay of one run of schedule_offset + iterations instead of
    # starting high again, and the SH degree they already reached.
    schedule_offset: int = Field(0, ge=0)
    initial_sh_degree: int = Field(0, ge=0, le=3)


@dataclass
class TrainResult:
    gaussians: GaussianTensors
    iterations: int
    seconds: float
    resumed_from: int
    train_loss: float
    n_gaussians: int


class TrainHook(Protocol):
    """Extra per-iteration behaviour (4D scenes): instance transforms of a
    view, a loss term, and a step of the hook's own parameters."""

    def transforms(self, view: View) -> Mapping[int, Any] | None: ...

    def regularizer(self) -> torch.Tensor | None: ...

    def step(self) -> None: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...

    # Optional: ``axis_factors(instance_ids) -> (N, 3) tensor | None`` (see the module doc) and
    # ``constrain(params, instance_ids)``, called without gradients after every optimizer step.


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
        self.opt = torch.optim.Adam([{"params": [self.params[n]], "lr": lrs[n], "name": n} for n in PARAM_NAMES],
                                    lr=0.0, eps=1e-15)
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


# -------------------------------------------------------------------- checkpoints
def save_checkpoint(model: GaussianModel, path: str | Path, iteration: int, gen: torch.Generator,
                    order: list[int], complete: bool, hook: TrainHook | None = None) -> None:
    """Write the Gaussians as a store at ``path`` and the trainer state
    beside it (removed when ``complete``)."""
    g = model.gaussians().detach()
    state_path = state_path_for(path)
    try:
        with writing(path):  # zarr's write errors name no file
            g.to_store(path, attrs={"iteration": iteration, "complete": complete,
                                    "active_sh_degree": sh_degree_at(iteration, model.cfg, model.max_degree),
                                    "trained_iterations": model.cfg.schedule_offset + iteration})
    except BaseException:
        _drop(state_path)  # an older state must not be resumed with a half-written store
        raise
    if complete:
        state_path.unlink(missing_ok=True)
        return
    opt_state = {name: {"exp_avg": model.opt.state[model.params[name]]["exp_avg"],
                        "exp_avg_sq": model.opt.state[model.params[name]]["exp_avg_sq"],
                        "step": model.opt.state[model.params[name]]["step"]}
                 for name in PARAM_NAMES if model.params[name] in model.opt.state}
    tmp = state_path.with_suffix(".tmp")
    try:  # a full disk: OSError ENOSPC naming the file, no partial file left
        torch_save({"iteration": iteration, "opt": opt_state, "rng": gen.get_state(), "order": order,
                    "grad_accum": model.grad_accum, "denom": model.denom, "max_radii": model.max_radii,
                    "max_degree": model.max_degree, "hook": None if hook is None else hook.state_dict()}, tmp)
    except BaseException:
        _drop(state_path)  # the older state does not match the store just written
        raise
    tmp.replace(state_path)


def _drop(path: Path) -> None:
    """Remove a stale trainer state; failing to (a read-only disk) changes nothing."""
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def load_checkpoint(path: str | Path, cfg: TrainConfig, extent: float, gen: torch.Generator,
                    hook: TrainHook | None = None) -> tuple[GaussianModel, int, list[int]] | None:
    """The model, next iteration and view order of a resumable checkpoint."""
    state_path = state_path_for(path)
    if not state_path.is_file():
        return None
    state = torch.load(state_path, weights_only=False)
    g = GaussianTensors.from_store(path)
    model = GaussianModel(g, cfg, extent)
    for name, st in state["opt"].items():
        model.opt.state[model.params[name]] = {"exp_avg": st["exp_avg"], "exp_avg_sq": st["exp_avg_sq"],
                                               "step": st["step"]}
    model.grad_accum, model.denom, model.max_radii = state["grad_accum"], state["denom"], state["max_radii"]
    gen.set_state(state["rng"])
    if hook is not None and state.get("hook") is not None:
        hook.load_state_dict(state["hook"])
    return model, int(state["iteration"]), list(state["order"])


def _finished_store(path: str | Path | None, cfg: TrainConfig) -> GaussianTensors | None:
    if path is None or "://" in str(path) or not (Path(path) / "zarr.json").is_file():
        return None
    try:
        store = GaussianStore.open(path)
    except ValueError:
        return None
    a = store.attrs
    if a.get("complete") and int(a.get("iteration", -1)) >= cfg.iterations:
        return GaussianTensors.from_store(store)
    return None


# -------------------------------------------------------------------- training
def train(views: Sequence[View], init: GaussianTensors, cfg: TrainConfig, extent: float,
          checkpoint_path: str | Path | None = None,
          progress: Callable[[float, str], None] | None = None,
          hook: TrainHook | None = None) -> TrainResult:
    """Train Gaussians on ``views`` starting from ``init`` (or from the
    checkpoint at ``checkpoint_path`` when one is there). ``hook`` adds
    per-view instance transforms and their learnable corrections (4D)."""
    if not views:
        raise ValueError("no training views")
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(cfg.seed)
    done = _finished_store(checkpoint_path, cfg)
    if done is not None:
        return TrainResult(done, cfg.iterations, 0.0, cfg.iterations, float("nan"), done.n)
    resumed = load_checkpoint(checkpoint_path, cfg, extent, gen, hook) if checkpoint_path else None
    if resumed is not None:
        model, start, order = resumed
    else:
        model, start, order = GaussianModel(init, cfg, extent), 0, []
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    axis_fn = getattr(hook, "axis_factors", None) if hook is not None else None
    constrain_fn = getattr(hook, "constrain", None) if hook is not None else None

    def _factors() -> torch.Tensor | None:
        return None if axis_fn is None or model.instance_ids is None else axis_fn(model.instance_ids)

    factors = _factors()
    loss_ema = 0.0
    it = start
    while it < cfg.iterations:
        it += 1  # INRIA counts iterations from 1
        for group in model.opt.param_groups:
            if group["name"] == "means":
                group["lr"] = log_linear_lr(cfg.schedule_offset + it, cfg.lr_means_init * extent,
                                            cfg.lr_means_final * extent, cfg.schedule_offset + cfg.iterations)
        degree = sh_degree_at(it, cfg, model.max_degree)
        if not order:
            order = torch.randperm(len(views), generator=gen).tolist()
        view = views[order.pop()]
        tf = hook.transforms(view) if hook is not None else None
        out = render(model.gaussians(), view.camera, sh_degree=degree, background=bg, instance_transforms=tf)
        out.meta["means2d"].retain_grad()
        loss = photometric_loss(out.rgb, view.image, cfg.lambda_dssim, mask=view.loss_mask)
        reg = hook.regularizer() if hook is not None else None
        if reg is not None:
            loss = loss + reg
        loss.backward()
        lv = float(loss.detach())
        loss_ema = lv if it == start + 1 else 0.6 * lv + 0.4 * loss_ema
        with torch.no_grad():
            if it < cfg.densify_until:
                model.add_stats(out.meta, view.camera.width, view.camera.height)
                if it > cfg.densify_from and it % cfg.densify_every == 0:
                    # INRIA prunes by screen/world size only after the first opacity reset.
                    limit = cfg.max_screen_size if 0 < cfg.opacity_reset_every < it else None
                    model.densify_and_prune(gen, limit, factors)
                    factors = _factors()
                if cfg.opacity_reset_every > 0 and it % cfg.opacity_reset_every == 0:
                    model.reset_opacity()
        means_before = model.params["means"].detach().clone() if factors is not None else None
        model.opt.step()
        if means_before is not None:  # position steps in world units (per-axis lr / factor)
            with torch.no_grad():
                m = model.params["means"]
                m.copy_(means_before + (m - means_before) / factors)
        model.opt.zero_grad(set_to_none=True)
        if constrain_fn is not None and model.instance_ids is not None:
            with torch.no_grad():
                constrain_fn(model.params, model.instance_ids)
        if hook is not None:
            hook.step()
        out_of_time = cfg.time_budget_s > 0 and time.perf_counter() - t0 > cfg.time_budget_s
        if checkpoint_path and ((cfg.checkpoint_every and it % cfg.checkpoint_every == 0) or out_of_time):
            save_checkpoint(model, checkpoint_path, it, gen, order, complete=False, hook=hook)
        if progress is not None and (it % 25 == 0 or it == cfg.iterations):
            progress(it / cfg.iterations, f"iteration {it}/{cfg.iterations}, {model.n} Gaussians, loss {loss_ema:.4f}")
        if out_of_time:
            break
    if checkpoint_path:
        save_checkpoint(model, checkpoint_path, it, gen, order, complete=it >= cfg.iterations, hook=hook)
    return TrainResult(model.gaussians().detach(), it, time.perf_counter() - t0, start, loss_ema, model.n)


def evaluate(gaussians: GaussianTensors, views: Sequence[View], background: Sequence[float] = (0.0, 0.0, 0.0),
             transforms: Callable[[View], Mapping[int, Any] | None] | None = None) -> dict[str, float]:
    """Mean PSNR over ``views`` (and per-view values); ``transforms`` gives a
    view's instance transforms (4D)."""
    values = []
    with torch.no_grad():
        for v in views:
            out = render(gaussians, v.camera, background=torch.tensor(background, dtype=torch.float32),
                         instance_transforms=None if transforms is None else transforms(v))
            values.append(psnr(out.rgb, v.image))
    return {"psnr": float(np.mean(values)) if values else float("nan"), "psnr_per_view": values}
