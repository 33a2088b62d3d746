"""The inference-only forward renderer (render/infer.py) against the numba
autograd path it replaces when no gradient is needed, and against the
plain-torch pair reference: RGB, depth, alpha and feature channels, SH
degrees 0 and 3, float32 and float64, 4D instance transforms, colour
overrides, Gaussians beyond the frame edges, one and two threads."""

import math

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.render import tiles_numba as tn
from fpgs_flow.gaussians.synthetic import random_gaussians
from fpgs_flow.gaussians.tensors import GaussianTensors

CHANNELS = ("rgb", "alpha", "depth", "features")


def _cam(w=97, h=61):
    return Camera.look_at([0.3, 0.2, -3.0], [0, 0, 0], width=w, height=h, fov_x_deg=55)


def _max_diff(a, b):
    return {name: float((getattr(a, name) - getattr(b, name)).abs().max()) for name in CHANNELS if getattr(a, name) is not None}


def _three(g, cam, **kw):
    """The inference path, the numba autograd path and the torch reference, all without gradients."""
    with torch.no_grad():
        new = render(g, cam, **kw)
        old = render(g, cam, inference=False, **kw)
        ref = render(g, cam, backend="torch", **kw)
    assert "drawn" in new.meta and "visible" in old.meta  # each path was taken
    return new, old, ref


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("deg", [0, 3])
def test_matches_numba_and_reference(dtype, deg):
    g = random_gaussians(3000, sh_degree=deg, seed=1, log_scale_range=(-3.5, -2.0), dtype=dtype)
    feats = torch.randn(g.n, 3, dtype=dtype, generator=torch.Generator().manual_seed(2))
    new, old, ref = _three(g, _cam(), features=feats, background=(0.1, 0.2, 0.3))
    assert new.alpha.max() > 0.9 and new.meta["drawn"] > 2500  # a full, overlapping view
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    for other in (old, ref):
        diff = _max_diff(new, other)
        assert max(diff.values()) <= tol * (1 if other is old else 10), diff


def test_gaussians_beyond_the_frame_edges():
    # wide Gaussians centred outside the image reach into it: the cull must keep them
    g = random_gaussians(2000, sh_degree=1, seed=3, extent=2.5, log_scale_range=(-2.5, -0.5), dtype=torch.float64)
    new, old, _ = _three(g, _cam(64, 48), background=(0.5, 0.5, 0.5))
    assert max(_max_diff(new, old).values()) <= 1e-9
    m2d = old.meta["means2d"][old.meta["visible"]]
    outside = (m2d[:, 0] < 0) | (m2d[:, 0] > 64) | (m2d[:, 1] < 0) | (m2d[:, 1] > 48)
    assert int(outside.sum()) > 50  # drawn although centred off screen


def test_instance_transforms_and_hidden_instances():
    g = random_gaussians(2000, sh_degree=2, seed=4, log_scale_range=(-3.5, -2.0))
    ids = torch.arange(g.n) % 4 - 1  # -1 static, 0..2 instances
    g = GaussianTensors(g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, instance_ids=ids)
    c, s = math.cos(0.4), math.sin(0.4)
    turn = np.array([[c, -s, 0, 0.2], [s, c, 0, -0.1], [0, 0, 1, 0.3], [0, 0, 0, 1.0]])
    stretched = np.diag([1.5, 0.8, 1.2, 1.0])  # scale baked in, as KITTI-360 boxes
    for tf in ({0: turn, 1: torch.as_tensor(stretched)}, {}, None):  # instance 2 hidden; all hidden; none moved
        new, old, ref = _three(g, _cam(), instance_transforms=tf)
        assert max(_max_diff(new, old).values()) <= 1e-4 and max(_max_diff(new, ref).values()) <= 1e-3


def test_a_pose_of_an_instance_the_scene_lacks_is_not_inverted():
    # a drive's boxes name instances a segment has no Gaussians of; a degenerate pose of one is harmless
    g = random_gaussians(500, sh_degree=1, seed=6, log_scale_range=(-3.5, -2.0))
    g = GaussianTensors(g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, instance_ids=torch.arange(g.n) % 2 - 1)
    with torch.no_grad():
        with_extra = render(g, _cam(), instance_transforms={0: np.eye(4), 7: np.zeros((4, 4))})
        without = render(g, _cam(), instance_transforms={0: np.eye(4)})
    assert torch.equal(with_extra.rgb, without.rgb)


def test_colour_override_and_background():
    g = random_gaussians(1500, sh_degree=3, seed=5, log_scale_range=(-3.5, -2.0))
    colors = torch.rand(g.n, 3, generator=torch.Generator().manual_seed(6))
    new, old, _ = _three(g, _cam(), colors=colors, background=torch.tensor([0.2, 0.4, 0.6]), sh_degree=1)
    assert max(_max_diff(new, old).values()) <= 1e-4


def test_dispatch_follows_gradients():
    g = random_gaussians(300, sh_degree=0, seed=7, log_scale_range=(-3.5, -2.0))
    assert "drawn" in render(g, _cam()).meta  # no input requires grad
    g.means.requires_grad_(True)
    assert "visible" in render(g, _cam()).meta  # training: the autograd path
    with torch.no_grad():
        assert "drawn" in render(g, _cam()).meta


def test_empty_views():
    g = random_gaussians(200, sh_degree=0, seed=8, log_scale_range=(-3.5, -2.0))
    behind = GaussianTensors(g.means - torch.tensor([0, 0, 10.0]), g.quats, g.log_scales, g.opacity_logits, g.sh)
    for scene in (behind, GaussianTensors(*(t[:0] for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)))):
        r = render(scene, _cam(), background=(0.5, 0.25, 0.0))
        assert torch.all(r.alpha == 0) and torch.all(r.depth == 0)
        assert torch.allclose(r.rgb, torch.tensor([0.5, 0.25, 0.0]).expand_as(r.rgb))


def test_threads_give_the_same_image():
    g = random_gaussians(3000, sh_degree=1, seed=9, log_scale_range=(-3.5, -2.0))
    before = tn.numba.get_num_threads()
    try:
        tn.set_threads(1)
        one = render(g, _cam())
        tn.set_threads(2)
        two = render(g, _cam())
    finally:
        tn.set_threads(before)
    assert torch.equal(one.rgb, two.rgb) and torch.equal(one.alpha, two.alpha)
