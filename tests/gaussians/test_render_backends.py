"""CPU render backends against the brute-force dense reference."""

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.render import render, resolve_backend
from fpgs_flow.gaussians.synthetic import random_gaussians
from fpgs_flow.gaussians.tensors import GaussianTensors

BACKENDS = ["cpu", "torch"]


def _cam(w=37, h=29, eye=(0.3, 0.2, -3.0)):
    return Camera.look_at(list(eye), [0, 0, 0], width=w, height=h, fov_x_deg=55)


def _scene(n=250, dtype=torch.float64, seed=0, deg=2):
    return random_gaussians(n, sh_degree=deg, seed=seed, log_scale_range=(-3.5, -2.0), dtype=dtype)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("size", [(37, 29), (16, 16), (33, 1), (1, 17)])
def test_matches_dense_reference(backend, dtype, size):
    g = _scene(dtype=dtype)
    feats = torch.randn(g.n, 4, dtype=dtype, generator=torch.Generator().manual_seed(1))
    cam = _cam(*size)
    ref = render(g, cam, backend="dense", features=feats, background=(0.1, 0.2, 0.3))
    out = render(g, cam, backend=backend, features=feats, background=(0.1, 0.2, 0.3))
    assert ref.alpha.max() > 0.3  # the view is not empty
    for name in ("rgb", "alpha", "features"):
        diff = (getattr(out, name) - getattr(ref, name)).abs().max().item()
        assert diff <= 1e-5, (name, diff)
    assert (out.depth - ref.depth).abs().max().item() <= 1e-4  # depths are ~3, relative 3e-5


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradients_match_dense(backend):
    g = _scene(n=150)
    feats = torch.randn(g.n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

    def grads(be):
        leaves = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, feats)]
        r = render(GaussianTensors(*leaves[:5]), _cam(), backend=be, features=leaves[5], background=(0.1, 0.2, 0.3))
        w = torch.Generator().manual_seed(7)
        loss = sum((x * torch.randn(x.shape, generator=w, dtype=x.dtype)).sum() for x in (r.rgb, r.alpha, r.depth, r.features))
        loss.backward()
        return [t.grad for t in leaves]

    for a, b in zip(grads(backend), grads("dense")):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10 * b.abs().max().item() + 1e-12)


@pytest.mark.parametrize("cap", [None, 1])
def test_numba_preprocessing_gradients_at_sh_degree_3(cap):
    # render.prep_numba's hand-written backward (covariance, projection, SH of every degree) against autograd
    g = random_gaussians(200, sh_degree=3, seed=2, log_scale_range=(-3.5, -2.0), dtype=torch.float64)

    def grads(be):
        leaves = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)]
        r = render(GaussianTensors(*leaves), _cam(), backend=be, sh_degree=cap, background=(0.1, 0.2, 0.3))
        r.meta["means2d"].retain_grad()
        w = torch.Generator().manual_seed(7)
        (sum((x * torch.randn(x.shape, generator=w, dtype=x.dtype)).sum() for x in (r.rgb, r.alpha, r.depth))).backward()
        return [t.grad for t in leaves] + [r.meta["means2d"].grad, r.meta["radii"]]

    for a, b in zip(grads("cpu"), grads("dense")):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10 * b.abs().max().item() + 1e-12)


def test_gradcheck_all_parameters_float64():
    g = random_gaussians(5, sh_degree=1, seed=5, log_scale_range=(-1.5, -1.0), dtype=torch.float64)
    cam = Camera.look_at([0.0, 0.0, -3.0], [0, 0, 0], width=9, height=7, fov_x_deg=50)
    feats = torch.randn(5, 2, dtype=torch.float64)

    def f(m, q, s, o, sh, ft):
        r = render(GaussianTensors(m, q, s, o, sh), cam, backend="cpu", features=ft, background=(0.2, 0.1, 0.0))
        return r.rgb, r.alpha, r.features

    inputs = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, feats)]
    assert render(GaussianTensors(*inputs[:5]), cam).alpha.max() > 0.2
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS + ["dense"])
def test_empty_view_and_behind_camera(backend):
    g = _scene(n=50)
    cam = _cam()
    behind = GaussianTensors(g.means - torch.tensor([0, 0, 10.0], dtype=g.means.dtype), g.quats, g.log_scales,
                             g.opacity_logits, g.sh)  # all z < 0 in the camera
    r = render(behind, cam, backend=backend, background=(0.5, 0.25, 0.0))
    assert torch.all(r.alpha == 0)
    assert torch.allclose(r.rgb, torch.tensor([0.5, 0.25, 0.0], dtype=r.rgb.dtype).expand_as(r.rgb))
    assert torch.all(r.depth == 0)
    empty = GaussianTensors(*(t[:0] for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)))
    r0 = render(empty, cam, backend=backend)
    assert r0.rgb.shape == (cam.height, cam.width, 3) and torch.all(r0.rgb == 0)


def test_gaussian_behind_camera_does_not_leak():
    g = _scene(n=80)
    cam = _cam()
    base = render(g, cam, backend="cpu")
    extra = GaussianTensors(torch.cat([g.means, torch.tensor([[0.3, 0.2, -3.5]], dtype=g.means.dtype)]),
                            torch.cat([g.quats, g.quats[:1]]), torch.cat([g.log_scales, g.log_scales[:1] + 3]),
                            torch.cat([g.opacity_logits, torch.tensor([5.0], dtype=g.means.dtype)]),
                            torch.cat([g.sh, g.sh[:1]]))
    with_behind = render(extra, cam, backend="cpu")
    assert torch.equal(base.rgb, with_behind.rgb)


def test_depth_of_single_opaque_gaussian():
    d = 4.0
    g = GaussianTensors(torch.tensor([[0.0, 0.0, d]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), -1.0),
                        torch.tensor([8.0]), torch.zeros(1, 1, 3))
    r = render(g, Camera(21, 21, 20.0, 20.0, 10.5, 10.5))
    assert r.alpha[10, 10] > 0.98
    assert abs(r.depth[10, 10].item() - d) < 1e-4
    assert abs(r.rgb[10, 10, 0].item() - 0.5 * r.alpha[10, 10].item()) < 1e-5  # SH dc 0 -> colour 0.5


def test_instance_transforms_move_only_that_instance():
    g = random_gaussians(60, sh_degree=0, seed=2, log_scale_range=(-3.0, -2.5))
    ids = torch.full((60,), -1, dtype=torch.int64)
    ids[:30] = 7
    g.instance_ids = ids
    cam = _cam()
    shift = np.eye(4)
    shift[0, 3] = 0.4
    moved = render(g, cam, instance_transforms={7: shift})
    manual = GaussianTensors(torch.cat([g.means[:30] + torch.tensor([0.4, 0, 0]), g.means[30:]]), g.quats,
                             g.log_scales, g.opacity_logits, g.sh)
    ref = render(manual, cam)
    assert (moved.rgb - ref.rgb).abs().max() < 1e-5
    hidden = render(g, cam, instance_transforms={8: shift})  # instance 7 has no pose: hidden
    static_only = GaussianTensors(*(t[30:] for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)))
    assert (hidden.rgb - render(static_only, cam).rgb).abs().max() < 1e-6
    # A scaled box (scale baked in, as KITTI-360) scales the covariance too.
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    big = render(g, cam, instance_transforms={7: scaled})
    assert not torch.allclose(big.rgb, render(g, cam, instance_transforms={7: np.eye(4)}).rgb)


def test_backend_selection_and_errors():
    assert resolve_backend("auto", torch.device("cpu")) in ("numba", "torch")
    with pytest.raises(ValueError, match="unknown render backend"):
        resolve_backend("vulkan", torch.device("cpu"))
    g = _scene(n=5)
    with pytest.raises(ValueError, match="features must be"):
        render(g, _cam(), features=torch.zeros(4, 2, dtype=torch.float64))


def test_sh_degree_cap_changes_colour_only_with_rest_coefficients():
    g = _scene(n=100, deg=3)
    full = render(g, _cam(), backend="cpu")
    dc = render(g, _cam(), backend="cpu", sh_degree=0)
    assert not torch.allclose(full.rgb, dc.rgb)
    assert torch.allclose(full.alpha, dc.alpha)


def test_check_gsplat_tool_exits_cleanly_without_cuda(capsys, monkeypatch):
    import json

    if torch.cuda.is_available():
        pytest.skip("CUDA present: run tools/check_gsplat.py itself")
    from support.script_modules import load_script

    mod = load_script("tools/check_gsplat.py")
    monkeypatch.setattr("sys.argv", ["check_gsplat.py"])
    assert mod.main() == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["skipped"] is True and "CUDA" in out["reason"]
