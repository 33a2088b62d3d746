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
such a checkpoint and reproduces the uninterrupted run exactly. The
trainable Gaussians, their optimizer and the densification are
:class:`fpgs_flow.recon.model.GaussianModel`.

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
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypedDict

import numpy as np
import torch

from ..gaussians.render import render
from ..gaussians.store import GaussianStore
from ..gaussians.tensors import GaussianTensors
from ..os_failures import torch_save, writing
from .losses import photometric_loss, psnr
from .model import PARAM_NAMES, GaussianModel, TrainConfig, log_linear_lr, sh_degree_at
from .views import View

STATE_SUFFIX = ".trainer_state.pt"


def state_path_for(store_path: str | Path) -> Path:
    """Where the trainer state of a checkpoint store lives (beside it)."""
    p = Path(store_path)
    return p.with_name(p.name + STATE_SUFFIX)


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


class Evaluation(TypedDict):
    """Held-out PSNR in dB: the mean (NaN without views) and one per view."""

    psnr: float
    psnr_per_view: list[float]


def evaluate(gaussians: GaussianTensors, views: Sequence[View], background: Sequence[float] = (0.0, 0.0, 0.0),
             transforms: Callable[[View], Mapping[int, Any] | None] | None = None) -> Evaluation:
    """Mean PSNR over ``views`` (and per-view values); ``transforms`` gives a
    view's instance transforms (4D)."""
    values: list[float] = []
    with torch.no_grad():
        for v in views:
            out = render(gaussians, v.camera, background=torch.tensor(background, dtype=torch.float32),
                         instance_transforms=None if transforms is None else transforms(v))
            values.append(psnr(out.rgb, v.image))
    return {"psnr": float(np.mean(values)) if values else float("nan"), "psnr_per_view": values}
