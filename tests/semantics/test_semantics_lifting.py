"""Lifting latents onto Gaussians (average and distill) and the debug pictures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.tensors import GaussianTensors
from fpgs_flow.semantics import debug
from fpgs_flow.semantics.lifting import (
    ListViews,
    class_accuracy,
    classify,
    lift,
    lift_average,
    lift_distill,
)
from support.semantic_scenes import D, cameras, wall_scene


def target_maps(g, cls, codes, cams):
    """Per-pixel class code of the front-most covering class (hard labels, as an image segmentation)."""
    maps = []
    onehot = torch.nn.functional.one_hot(cls, codes.shape[0]).float()
    for cam in cams:
        with torch.no_grad():
            r = render(g, cam, features=onehot)
        pix = r.features.argmax(-1)
        z = codes[pix] * (r.alpha > 0.3).float()[..., None]
        maps.append(z.numpy())
    return maps


def test_average_matches_bruteforce_weights():
    g, cls, codes = wall_scene(nx=6, ny=4)
    cams = cameras(2, 24, 18)
    maps = target_maps(g, cls, codes, cams)
    res = lift_average(g, ListViews(cams, maps))
    # brute force: render each Gaussian's one-hot feature to get its weight map
    n = g.n
    num = torch.zeros(n, D, dtype=torch.float64)
    den = torch.zeros(n, dtype=torch.float64)
    eye = torch.eye(n)
    for cam, z in zip(cams, maps):
        with torch.no_grad():
            w = render(g, cam, features=eye).features.double()  # (H, W, N): weight of each Gaussian per pixel
        num += torch.einsum("hwn,hwd->nd", w, torch.from_numpy(z).double())
        den += w.sum((0, 1))
    seen = den > 1e-8
    torch.testing.assert_close(res.weight[seen], den[seen], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(res.latents[seen].double(), num[seen] / den[seen, None], rtol=1e-3, atol=1e-4)
    assert torch.all(res.latents[~seen] == 0)


def test_average_and_distill_recover_classes():
    g, cls, codes = wall_scene()
    cams = cameras(4)
    views = ListViews(cams, target_maps(g, cls, codes, cams))
    opacity = torch.sigmoid(g.opacity_logits)
    avg = lift("average", g, views)
    acc_avg = class_accuracy(classify(avg.latents, codes), cls, opacity * avg.seen)
    dist = lift_distill(g, views, iterations=300, lr=0.05, init="zeros")
    acc_dist = class_accuracy(classify(dist.latents, codes), cls, opacity * avg.seen)
    assert acc_avg >= 0.95, acc_avg
    assert acc_dist >= 0.9, acc_dist
    assert dist.final_loss is not None and dist.iterations == 300
    # geometry untouched
    assert not g.means.requires_grad


def test_distill_is_deterministic_and_rejects_bad_init():
    g, cls, codes = wall_scene(nx=6, ny=4)
    cams = cameras(2, 24, 18)
    views = ListViews(cams, target_maps(g, cls, codes, cams))
    a = lift_distill(g, views, iterations=5, seed=3)
    b = lift_distill(g, views, iterations=5, seed=3)
    torch.testing.assert_close(a.latents, b.latents)
    with pytest.raises(ValueError, match="init"):
        lift_distill(g, views, iterations=1, init="ones")
    with pytest.raises(ValueError, match="method"):
        lift("median", g, views)


def test_debug_pictures(tmp_path):
    g, cls, codes = wall_scene()
    cams = cameras(3)
    views = ListViews(cams, target_maps(g, cls, codes, cams))
    res = lift_average(g, views)
    cols = debug.pca_colors(res.latents, torch.sigmoid(g.opacity_logits))
    assert cols.shape == (g.n, 3) and float(cols.min()) >= 0 and float(cols.max()) <= 1
    # Gaussians of one class get one colour, classes differ
    means = torch.stack([cols[cls == c].mean(0) for c in range(3)])
    assert torch.cdist(means, means)[~torch.eye(3, dtype=bool)].min() > 0.2
    img = debug.render_pca(g, res.latents, cams[0])
    assert img.shape == (36, 48, 3) and img.dtype == np.uint8
    # similarity of a class-1 query: high on class-1 Gaussians
    sim = debug.gaussian_similarity(res.latents, lambda z: z, codes[1].numpy())
    assert sim[cls == 1].mean() > 0.9 and sim[cls != 1].mean() < sim[cls == 1].mean() - 0.3
    heat = debug.render_similarity(g, sim, cams[0], rgb=debug.render_rgb(g, cams[0]))
    assert heat.shape == (36, 48, 3)
    p = debug.write_png(tmp_path / "pca.png", img)
    assert p.stat().st_size > 0
    q = debug.reference_patch_feature(views[0][1], 0.5, 0.5)
    assert q.shape == (D,)


def test_instance_transforms_from_objects_parquet(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from fpgs_flow.semantics.views import read_instance_transforms

    assert read_instance_transforms(tmp_path) is None
    m = np.eye(4)
    m[0, 3] = 2.0
    pq.write_table(pa.Table.from_pylist([
        {"instance_id": 5, "semantic_id": 26, "label": "car", "frame_index": 3, "obj_to_world": m.ravel().tolist(),
         "sequence": "s"}]), tmp_path / "objects.parquet")
    tr = read_instance_transforms(tmp_path)
    assert list(tr) == [("s", 3)] and np.allclose(tr[("s", 3)][5], m)


def test_sparse_adam_matches_adam_on_dense_gradients_and_skips_unseen_rows():
    from fpgs_flow.semantics.lifting import SparseAdam

    torch.manual_seed(0)
    a = torch.randn(5, 3, requires_grad=True)
    b = a.detach().clone().requires_grad_(True)
    ref = torch.optim.Adam([a], lr=0.01)
    sp = SparseAdam(b, lr=0.01)
    grads = [torch.randn(5, 3) for _ in range(4)]
    for gr in grads:  # every row has a gradient: identical to torch's Adam
        a.grad, b.grad = gr.clone(), gr.clone()
        ref.step()
        sp.step()
    torch.testing.assert_close(a, b)
    # rows 0-1 lose their gradient: torch's Adam keeps moving them, SparseAdam does not
    frozen_a, frozen_b = a.detach()[:2].clone(), b.detach()[:2].clone()
    for _ in range(3):
        gr = torch.randn(5, 3)
        gr[:2] = 0
        a.grad, b.grad = gr.clone(), gr.clone()
        ref.step()
        assert sp.step() == 3
    assert not torch.allclose(a.detach()[:2], frozen_a)
    torch.testing.assert_close(b.detach()[:2], frozen_b, rtol=0, atol=0)
    assert torch.all(sp.t[:2] == 4) and torch.all(sp.t[2:] == 7)


def test_distill_sparse_adam_recovers_classes_and_leaves_unseen_gaussians():
    g, cls, codes = wall_scene()
    # one extra Gaussian far behind the cameras: no view reaches it
    g = GaussianTensors(means=torch.cat([g.means, torch.tensor([[0.0, 0.0, -50.0]])]),
                        quats=torch.cat([g.quats, g.quats[:1]]), log_scales=torch.cat([g.log_scales, g.log_scales[:1]]),
                        opacity_logits=torch.cat([g.opacity_logits, g.opacity_logits[:1]]),
                        sh=torch.cat([g.sh, g.sh[:1]]))
    cls = torch.cat([cls, torch.tensor([0])])
    cams = cameras(4)
    views = ListViews(cams, target_maps(g, cls, codes, cams))
    opacity = torch.sigmoid(g.opacity_logits)
    seen = lift_average(g, views).seen
    assert not seen[-1] and seen[:-1].all()
    dist = lift_distill(g, views, iterations=200, lr=0.05, init="randn", optimizer="sparse_adam", lr_final=0.005)
    acc = class_accuracy(classify(dist.latents, codes), cls, opacity * seen)
    assert acc >= 0.95, acc
    start = torch.randn(g.n, D, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(dist.latents[-1], start[-1], rtol=0, atol=0)
    with pytest.raises(ValueError, match="optimizer"):
        lift_distill(g, views, iterations=1, optimizer="sgd")
    with pytest.raises(ValueError, match="positive"):
        lift_distill(g, views, iterations=1, lr_final=0.0)


def test_distill_callback_can_stop_early():
    g, cls, codes = wall_scene(nx=6, ny=4)
    cams = cameras(2, 24, 18)
    views = ListViews(cams, target_maps(g, cls, codes, cams))
    seen_its = []

    def cb(it, lat):
        seen_its.append(it)
        return it == 7

    res = lift_distill(g, views, iterations=50, init="zeros", callback=cb)
    assert seen_its == list(range(1, 8)) and res.iterations == 7
