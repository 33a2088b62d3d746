"""4D training in world units: box-local instance Gaussians densify by their
world size, take position steps of the world learning rate, stay in their
unit cube, and views with large moving boxes are drawn more often. Tiny
synthetic scenes only (a few Gaussians, 16x12 views)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

SEQ = "2013_05_28_drive_0000_sync"
SIZE = (4.0, 2.0, 1.5)


def _tracks(frames=(0, 1, 2), x0: float = 0.0):
    from fpgs_flow.dynamic.boxes import BoxTracks, InstanceTrack

    boxes = []
    for f in frames:
        m = np.eye(4)
        m[:3, :3] = np.diag(SIZE)
        m[:3, 3] = (x0 + 0.5 * f, 0.0, 8.0)
        boxes.append(m)
    tr = InstanceTrack(26001, 26, "car", np.array(frames), np.stack(boxes))
    return BoxTracks(SEQ, {26001: tr}, {f: 0.1 * f for f in frames})


def _view(frame: int, w: int = 16, h: int = 12, f: float = 12.0):
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.recon.views import View

    cam = Camera(w, h, f, f, w / 2, h / 2, np.eye(4), frame_index=frame)  # looking down +Z
    img = torch.linspace(0, 1, w * h * 3).reshape(h, w, 3)
    return View(cam, img, f"v{frame}")


def _scene(n_static: int = 4, n_inst: int = 4, inst_scale: float = 0.05):
    """Static Gaussians near z=12 and instance Gaussians inside the box
    (box centre z=8 in the world, local coordinates in the unit cube)."""
    from fpgs_flow.gaussians.tensors import GaussianTensors

    rng = np.random.default_rng(0)
    n = n_static + n_inst
    means = np.concatenate([rng.uniform(-1, 1, (n_static, 3)) + [0, 0, 12], rng.uniform(-0.3, 0.3, (n_inst, 3))])
    log_s = np.log(np.concatenate([np.full((n_static, 3), 0.3), np.full((n_inst, 3), inst_scale)]))
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    ids = torch.tensor([-1] * n_static + [26001] * n_inst)
    return GaussianTensors(torch.tensor(means, dtype=torch.float32), quats, torch.tensor(log_s, dtype=torch.float32),
                           torch.zeros(n), torch.rand(n, 1, 3, generator=torch.Generator().manual_seed(1)) - 0.5,
                           instance_ids=ids)


def test_axis_factors_are_the_box_sizes():
    from fpgs_flow.dynamic.train import BoxHook

    hook = BoxHook(_tracks())
    f = hook.axis_factors(torch.tensor([-1, 26001, 7]))
    assert torch.allclose(f, torch.tensor([[1.0, 1, 1], list(SIZE), [1, 1, 1]]))
    assert BoxHook(_tracks(), world_units=False).axis_factors(torch.tensor([26001])) is None


def test_densification_compares_world_scales():
    """A local scale of 0.1 is 0.4 m along a 4 m box: above the clone limit
    (percent_dense * extent = 0.2) it must be split, not cloned; measured in
    box units (no factors) the same Gaussian would be cloned."""
    from fpgs_flow.dynamic.train import BoxHook
    from fpgs_flow.recon.trainer import GaussianModel, TrainConfig

    g = _scene(n_static=1, n_inst=1, inst_scale=0.1)
    g.opacity_logits[:] = 2.0
    cfg = TrainConfig(sh_degree=0, percent_dense=0.01)
    results = {}
    for world in (True, False):
        m = GaussianModel(g, cfg, extent=20.0)
        m.grad_accum, m.denom = torch.tensor([0.0, 1.0]), torch.ones(2)
        factors = BoxHook(_tracks(), world_units=world).axis_factors(m.instance_ids)
        if world:
            assert torch.allclose(m.world_max_scale(factors), torch.tensor([0.3, 0.4]))
        m.densify_and_prune(torch.Generator().manual_seed(0), None, factors)
        inst = m.instance_ids == 26001
        results[world] = (int(inst.sum()), torch.exp(m.params["log_scales"][inst]).max().item())
    assert results[True][0] == 2 and results[True][1] == pytest.approx(0.1 / 1.6, rel=1e-5)  # split
    assert results[False][0] == 2 and results[False][1] == pytest.approx(0.1, rel=1e-5)  # cloned


def test_instance_position_steps_are_world_steps_and_stay_in_the_cube():
    """First Adam step moves every coordinate by about lr: instance Gaussians
    in world units move lr / box size in the cube, i.e. lr in the world."""
    from fpgs_flow.dynamic.train import train_4d
    from fpgs_flow.recon.trainer import TrainConfig

    g = _scene()
    cfg = TrainConfig(iterations=1, sh_degree=0, densify_from=100, checkpoint_every=0,
                      lr_means_init=1e-3, lr_means_final=1e-3)
    views = [_view(1)]
    steps = {}
    for world in (True, False):
        res, _, _ = train_4d(views, g, _tracks(), cfg, extent=1.0, world_units=world, cube_margin=None)
        d = (res.gaussians.means - g.means).abs()
        inst = g.instance_ids >= 0
        moved = d[inst] > 0
        assert bool(moved.any())
        steps[world] = d[inst]
        assert torch.allclose(d[~inst][d[~inst] > 0], torch.tensor(1e-3), rtol=1e-2)  # static: lr
    ratio = steps[True] / steps[False].clamp_min(1e-12)
    sel = steps[False] > 5e-4
    assert torch.allclose(ratio[sel], (1 / torch.tensor(SIZE)).expand_as(ratio)[sel], rtol=1e-2)
    # the cube constraint: instance means pushed out of the box come back to its faces
    g2 = _scene()
    g2.means[4:] = torch.tensor([[0.7, -0.9, 0.2], [0.0, 0.0, 0.0], [0.5, 0.5, 0.6], [-2.0, 0.1, 0.1]])
    cfg2 = TrainConfig(iterations=1, sh_degree=0, densify_from=100, checkpoint_every=0, lr_means_init=1e-8,
                       lr_means_final=1e-8)
    res, _, _ = train_4d(views, g2, _tracks(), cfg2, extent=1.0, cube_margin=0.05)
    inst_means = res.gaussians.means[4:]
    assert float(inst_means.abs().max()) <= 0.55 + 1e-6
    assert torch.allclose(inst_means[0, :2], torch.tensor([0.55, -0.55])) and float(inst_means[1].abs().max()) < 1e-6
    res, _, _ = train_4d(views, g2, _tracks(), cfg2, extent=1.0, cube_margin=None)
    assert float(res.gaussians.means[4:].abs().max()) > 1.9  # unconstrained


def test_views_with_large_boxes_are_drawn_more_often():
    from fpgs_flow.dynamic.train import dynamic_view_repeats

    tracks = _tracks(frames=(0, 1, 2, 3), x0=0.0)
    # frame 3: box far to the side (out of the image); frame 0: centred, at 6 m (large)
    near = _view(0)
    near.camera.cam_to_world = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0], [0, 0, 0, 1]], float)
    far = _view(1)
    far.camera.cam_to_world = np.array([[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, -30.0], [0, 0, 0, 1]], float)
    side = _view(3)
    side.camera.cam_to_world = np.array([[1, 0, 0, 60.0], [0, 1, 0, 0], [0, 0, 1, 0.0], [0, 0, 0, 1]], float)
    views = [near, far, side]
    assert dynamic_view_repeats(views, tracks, 0.0) == [1, 1, 1]
    reps = dynamic_view_repeats(views, tracks, 1.0, max_repeats=4)
    assert reps[2] == 1 and reps[0] > reps[1] >= 1 and max(reps) <= 4


def test_instance_colours_are_view_independent_unless_asked():
    from fpgs_flow.dynamic.train import train_4d
    from fpgs_flow.recon.trainer import TrainConfig

    g0 = _scene()
    g = type(g0)(g0.means, g0.quats, g0.log_scales, g0.opacity_logits, torch.cat([g0.sh, torch.zeros(8, 3, 3)], 1),
                 instance_ids=g0.instance_ids)
    cfg = TrainConfig(iterations=3, sh_degree=1, sh_increase_every=1, densify_from=100, checkpoint_every=0)
    inst = g.instance_ids >= 0
    for view_dependent in (False, True):
        res, _, _ = train_4d([_view(1), _view(2)], g, _tracks(), cfg, extent=1.0, view_dependent_instances=view_dependent)
        rest = res.gaussians.sh[:, 1:]
        assert bool((rest[~inst] != 0).any())  # static Gaussians learn their SH band 1
        assert bool((rest[inst] != 0).any()) == view_dependent

