"""The trainer's fused Adam against torch's reference (single-tensor) Adam: same
parameters to float32 round-off, through the means lr decay, densification
surgery of the optimizer state (append, keep) and an opacity reset."""

import torch

from fpgs_flow.gaussians.synthetic import random_gaussians
from fpgs_flow.recon.model import PARAM_NAMES, GaussianModel, log_linear_lr
from fpgs_flow.recon.trainer import TrainConfig


def _reference_adam(model: GaussianModel) -> torch.optim.Adam:
    groups = [{"params": list(g["params"]), "lr": g["lr"], "name": g["name"]} for g in model.opt.param_groups]
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15, foreach=False, fused=False)


def _step(model: GaussianModel, grads: dict[str, torch.Tensor], lr_means: float) -> None:
    for group in model.opt.param_groups:
        if group["name"] == "means":
            group["lr"] = lr_means
    for k in PARAM_NAMES:
        model.params[k].grad = grads[k].clone()
    model.opt.step()
    model.opt.zero_grad(set_to_none=True)


def test_fused_adam_matches_reference_through_densification():
    cfg = TrainConfig(sh_degree=3)
    fused = GaussianModel(random_gaussians(300, sh_degree=3, seed=0), cfg, extent=2.0)
    ref = GaussianModel(random_gaussians(300, sh_degree=3, seed=0), cfg, extent=2.0)
    assert fused.opt.defaults["fused"]
    ref.opt = _reference_adam(ref)
    gen = torch.Generator().manual_seed(3)
    for it in range(1, 51):
        grads = {k: torch.randn(fused.params[k].shape, generator=gen) * 10.0 ** float(torch.randint(-6, 1, (1,), generator=gen))
                 for k in PARAM_NAMES}
        if it % 7 == 0:  # a row that this view does not see: zero gradient
            for k in PARAM_NAMES:
                grads[k][:50] = 0
        lr = log_linear_lr(it, cfg.lr_means_init * 2.0, cfg.lr_means_final * 2.0, 50)
        for m in (fused, ref):
            _step(m, grads, lr)
            if it == 20:  # clone 40 rows, then prune every third
                m.append({k: m.params[k].detach()[:40].clone() for k in PARAM_NAMES})
                keep = torch.ones(m.n, dtype=torch.bool)
                keep[::3] = False
                m.keep(keep)
            if it == 30:
                m.reset_opacity()
    assert fused.n == ref.n == 226
    for k in PARAM_NAMES:
        a, b = fused.params[k].detach(), ref.params[k].detach()
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), (k, float((a - b).abs().max()))
        sa, sb = fused.opt.state[fused.params[k]], ref.opt.state[ref.params[k]]
        assert float(sa["step"]) == float(sb["step"]) == 50
        for s in ("exp_avg", "exp_avg_sq"):
            assert torch.allclose(sa[s], sb[s], rtol=1e-5, atol=1e-12), (k, s)
