"""Adam for Gaussians that a step sees only some of."""

from __future__ import annotations

import torch


class SparseAdam:
    """Adam that updates only the rows with a non-zero gradient in this step,
    with per-row step counts for the bias correction (as gsplat's
    ``SelectiveAdam`` / 3DGS's sparse Adam for Gaussians outside the view).

    Plain Adam keeps moving a row for ~1/(1-beta1) = 10 steps after its last
    non-zero gradient (the first moment decays, the second barely does), so a
    Gaussian that one view in fifty sees moves ~10 x lr per visit in the
    direction of that visit, whatever the other views say."""

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.param, self.betas, self.eps = param, betas, eps
        self.param_groups = [{"lr": lr}]  # as torch optimizers, for learning-rate schedules
        self.m = torch.zeros_like(param)
        self.v = torch.zeros_like(param)
        self.t = torch.zeros(param.shape[0], dtype=torch.float64, device=param.device)

    @torch.no_grad()
    def step(self) -> int:
        """One step from ``param.grad``; returns the number of rows updated."""
        grad = self.param.grad
        if grad is None:
            return 0
        rows = torch.nonzero((grad.reshape(grad.shape[0], -1) != 0).any(-1), as_tuple=False)[:, 0]
        return self.step_rows(rows, grad[rows])

    @torch.no_grad()
    def step_rows(self, rows: torch.Tensor, grad: torch.Tensor) -> int:
        """One step of the rows ``rows`` with their gradient ``grad`` (len(rows), ...):
        for a caller that rendered only those rows and has their gradient alone."""
        if rows.numel() == 0:
            return 0
        b1, b2 = self.betas
        self.t[rows] += 1
        t = self.t[rows].reshape(-1, *([1] * (grad.dim() - 1)))
        m = self.m[rows].mul_(b1).add_(grad, alpha=1 - b1)
        v = self.v[rows].mul_(b2).addcmul_(grad, grad, value=1 - b2)
        self.m[rows], self.v[rows] = m, v
        mhat = m / (1 - b1 ** t).to(m.dtype)
        vhat = v / (1 - b2 ** t).to(v.dtype)
        self.param[rows] -= self.param_groups[0]["lr"] * mhat / (vhat.sqrt() + self.eps)
        return int(rows.numel())

    def zero_grad(self) -> None:
        self.param.grad = None
