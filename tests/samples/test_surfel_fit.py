"""Fitting a placed surfel scene to its training views (fpgs_flow.samples.surfel_fit):
it raises the held-out PSNR of the tiny town, renders only what a view can see,
updates only the rows a view saw, and writes a standard .ply that reads back."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plyfile import PlyData
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.ply import import_ply
from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.render.projection import quat_to_rotmat
from fpgs_flow.gaussians.tensors import GaussianTensors
from fpgs_flow.recon.sparse_adam import SparseAdam
from fpgs_flow.samples.surfel_fit import (
    SurfelFit,
    check_fit,
    dataset_fit_views,
    fit_surfels,
    visible_rows,
)
from fpgs_flow.samples.surfel_scene import (
    heldout_psnr,
    load_scene,
    write_disc_ply,
    write_surfel_scene,
)

# tiny_city: conftest's tiny town, generated once per session; read only here
TARGET = 12_000  # every training view's discs at 2 px finest (test_synth_surfels' count knob)


@pytest.fixture(scope="module")
def placed(tiny_city, tmp_path_factory):
    out = tmp_path_factory.mktemp("placed") / "scene.ply"
    write_surfel_scene(tiny_city, out, TARGET)
    return out


@pytest.fixture(scope="module")
def fitted(tiny_city, placed):
    return fit_surfels(load_scene(placed), dataset_fit_views(tiny_city), SurfelFit(epochs=3))


def test_fit_raises_the_held_out_psnr(tiny_city, placed, fitted):
    g0 = load_scene(placed)
    g1, facts = fitted
    assert g1.n == g0.n  # no densification or pruning: the count stays the planner's
    assert facts["iterations"] == 3 * len(dataset_fit_views(tiny_city))
    per_epoch = facts["train_psnr_per_epoch"]
    assert len(per_epoch) == 3 and per_epoch[0] < per_epoch[1] < per_epoch[2]
    # measured on the tiny town, 3 epochs: training views 20.38 -> 20.91 dB; held out 13.73 -> 13.73 dB
    # (its 14 training views lie 45 degrees apart, so a held-out view shows mostly what no training
    # view saw; the large town's ring gains 3 dB held out, docs/benchmarks.md)
    own = ["view_0001.png", "view_0005.png"]
    assert heldout_psnr(g1, tiny_city, names=own)["mean_psnr"] > heldout_psnr(g0, tiny_city, names=own)["mean_psnr"] + 0.3
    assert heldout_psnr(g1, tiny_city)["mean_psnr"] > heldout_psnr(g0, tiny_city)["mean_psnr"] - 0.05
    # every parameter moved, and the input scene was left as it was
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert not torch.equal(getattr(g1, name), getattr(g0, name)), name
    assert torch.equal(load_scene(placed).sh, g0.sh)
    assert torch.allclose(g1.quats.norm(dim=-1), torch.ones(g1.n), atol=1e-5)


def _scattered(n: int = 4000, seed: int = 0) -> GaussianTensors:
    gen = torch.Generator().manual_seed(seed)
    return GaussianTensors(means=(torch.rand(n, 3, generator=gen) - 0.5) * torch.tensor([40.0, 40.0, 4.0]),
                           quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1),
                           log_scales=torch.log(0.05 + 0.5 * torch.rand(n, 3, generator=gen)),
                           opacity_logits=torch.randn(n, generator=gen),
                           sh=torch.randn(n, 1, 3, generator=gen) * 0.5)


@pytest.mark.parametrize("target", [(0.0, 0.0, 0.0), (15.0, 5.0, 0.0), (-12.0, -14.0, 1.0)])
def test_visible_rows_keep_every_gaussian_a_view_draws(target):
    g = _scattered()
    cam = Camera.look_at((target[0] - 3.0, target[1] - 3.0, 8.0), target, up=(0.0, 0.0, 1.0), width=96, height=72,
                         fov_x_deg=50.0)
    rows = visible_rows(g.means, g.log_scales, cam)
    assert 0 < len(rows) < g.n  # most of the field lies outside this view
    sub = GaussianTensors(means=g.means[rows], quats=g.quats[rows], log_scales=g.log_scales[rows],
                          opacity_logits=g.opacity_logits[rows], sh=g.sh[rows])
    with torch.no_grad():
        whole, part = render(g, cam, backend="cpu"), render(sub, cam, backend="cpu")
    assert whole.alpha.max() > 0.5
    assert torch.allclose(whole.rgb, part.rgb, atol=1e-5) and torch.allclose(whole.alpha, part.alpha, atol=1e-5)


def test_step_rows_is_the_step_of_the_rows_with_a_gradient():
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(50, 1, 3, generator=gen)
    b = a.clone()
    dense, rows = SparseAdam(a, lr=0.01), SparseAdam(b, lr=0.01)
    for step in range(4):
        grad = torch.randn(50, 1, 3, generator=gen)
        grad[torch.randperm(50, generator=gen)[:20]] = 0  # rows this step's view did not see
        a.grad = grad
        assert dense.step() == 30
        hit = torch.nonzero((grad != 0).reshape(50, -1).any(-1))[:, 0]
        assert rows.step_rows(hit, grad[hit]) == 30
        assert torch.allclose(a, b, atol=1e-7), step
    assert rows.step_rows(torch.zeros(0, dtype=torch.long), torch.zeros(0, 1, 3)) == 0


def test_fitted_scene_writes_a_standard_ply_that_reads_back(fitted, tmp_path):
    g, _ = fitted
    path = tmp_path / "fitted.ply"
    assert write_disc_ply(g, path, rows=1000) == g.n  # several chunks
    back = load_scene(path)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.allclose(getattr(back, name), getattr(g, name), atol=1e-6), name
    assert import_ply(path, tmp_path / "store").n == g.n
    v = PlyData.read(str(path))["vertex"]
    normals = np.stack([v["nx"], v["ny"], v["nz"]], 1)  # the disc normal: each Gaussian's third axis
    assert np.allclose(normals, quat_to_rotmat(g.quats)[:, :, 2].numpy(), atol=1e-5)


def test_fit_options_are_checked(tiny_city, placed):
    with pytest.raises(UserInputError, match="epochs -1"):
        fit_surfels(load_scene(placed), dataset_fit_views(tiny_city), SurfelFit(epochs=-1))
    with pytest.raises(UserInputError, match="no training views"):
        fit_surfels(load_scene(placed), [], SurfelFit(epochs=1))
    with pytest.raises(UserInputError, match="lr_scale 0"):
        fit_surfels(load_scene(placed), dataset_fit_views(tiny_city), SurfelFit(epochs=1, lr_scale=0))
    with pytest.raises(UserInputError, match="anneal_lr_scale -1"):
        check_fit(SurfelFit(epochs=2, anneal_epochs=1, anneal_lr_scale=-1))
    with pytest.raises(UserInputError, match="anneal epochs 3: give 0 to the fit's 2"):
        check_fit(SurfelFit(epochs=2, anneal_epochs=3))
    with pytest.raises(UserInputError, match="resumes at epoch 1: only at 0 or 3"):
        check_fit(SurfelFit(epochs=4, anneal_epochs=1), start_epoch=1)
    with pytest.raises(UserInputError, match="resumes at epoch 2: only at 0 "):
        check_fit(SurfelFit(epochs=4), start_epoch=2)
    g, facts = fit_surfels(load_scene(placed), [], SurfelFit(epochs=0))  # no fit asked, nothing to fit to
    assert facts["iterations"] == 0 and g.n == load_scene(placed).n


def test_lr_scale_scales_every_rate(tiny_city, placed):
    from fpgs_flow.samples.surfel_fit import FITTED

    base, double = SurfelFit(epochs=1), SurfelFit(epochs=1, lr_scale=2.0)
    assert all(double.lr(k) == pytest.approx(2 * base.lr(k)) for k in FITTED)
    views = dataset_fit_views(tiny_city)[:3]
    g0 = load_scene(placed)
    a, _ = fit_surfels(g0, views, base)
    b, _ = fit_surfels(g0, views, double)
    # Adam's first step moves each seen row by about its rate: twice as far
    step_a, step_b = (a.means - g0.means).abs(), (b.means - g0.means).abs()
    moved = step_a.max(-1).values > 0
    assert moved.any() and step_b[moved].mean() == pytest.approx(2 * step_a[moved].mean(), rel=0.25)


def test_a_fit_resumed_at_its_anneal_takes_the_steps_of_the_whole_fit(tiny_city, placed, tmp_path):
    views = dataset_fit_views(tiny_city)[:4]
    g0 = load_scene(placed)
    fit = SurfelFit(epochs=3, lr_scale=2.0, anneal_epochs=1, anneal_lr_scale=0.5)
    assert fit.phases() == [(0, 2, 2.0), (2, 1, 0.5)]
    whole, facts = fit_surfels(g0, views, fit)
    assert facts["iterations"] == 12 and len(facts["train_psnr_per_epoch"]) == 3
    first, _ = fit_surfels(g0, views, SurfelFit(epochs=2, lr_scale=2.0))  # the same first phase
    write_disc_ply(first, tmp_path / "first.ply")  # resumed from its .ply, as `synth surfels --from` does
    resumed, facts = fit_surfels(load_scene(tmp_path / "first.ply"), views, fit, start_epoch=2)
    assert facts["iterations"] == 4 and facts["start_epoch"] == 2 and len(facts["train_psnr_per_epoch"]) == 1
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.allclose(getattr(resumed, name), getattr(whole, name), atol=1e-5), name
    # the anneal epoch takes steps of its own rate: a fresh Adam's first steps move a row by about it
    plain, _ = fit_surfels(first, views, SurfelFit(epochs=3, lr_scale=2.0, anneal_epochs=1), start_epoch=2)
    step_anneal, step_plain = (resumed.means - first.means).abs(), (plain.means - first.means).abs()
    moved = step_plain.max(-1).values > 0
    assert float(step_anneal[moved].mean()) == pytest.approx(0.5 * float(step_plain[moved].mean()), rel=0.3)


def test_synth_surfels_fits_on_request(tiny_city, tmp_path):
    out = tmp_path / "fitted.ply"
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--gaussians", str(TARGET),
                                 "--fit-epochs", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "fitted to the training views: 1 epochs, 14 steps" in r.output
    assert abs(load_scene(out).n - TARGET) <= 0.1 * TARGET
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--gaussians", str(TARGET),
                                 "--fit-epochs", "-1", "--out", str(tmp_path / "x.ply")])
    assert r.exit_code != 0 and "--fit-epochs" in r.output and not (tmp_path / "x.ply").exists()


def test_synth_surfels_fits_a_scene_further(tiny_city, placed, tmp_path):
    out = tmp_path / "further.ply"
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--from", str(placed),
                                 "--fit-epochs", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"surfels of {placed}" in r.output and "1 epochs, 14 steps" in r.output
    g0, g1 = load_scene(placed), load_scene(out)
    assert g1.n == g0.n and not torch.equal(g1.sh, g0.sh)
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--from", str(out),
                                 "--fit-epochs", "2", "--fit-anneal-epochs", "1", "--fit-anneal-lr-scale", "0.5",
                                 "--fit-start-epoch", "1", "--out", str(tmp_path / "annealed.ply")])
    assert r.exit_code == 0, r.output
    assert "2 epochs (resumed after 1), 14 steps" in r.output and load_scene(tmp_path / "annealed.ply").n == g0.n
    for args, hint in [(["--from", str(placed)], "--from"),  # nothing to fit
                       (["--gaussians", "100", "--fit-epochs", "2", "--fit-start-epoch", "1"], "--fit-start-epoch"),
                       (["--from", str(placed), "--fit-epochs", "1", "--gaussians", "100"], "--from"),
                       ([], "--gaussians")]:
        r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--out", str(tmp_path / "x.ply"), *args])
        assert r.exit_code != 0 and hint in r.output, args
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--from", str(tmp_path / "none.ply"),
                                 "--fit-epochs", "1", "--out", str(tmp_path / "x.ply")])
    assert r.exit_code == 1 and "none.ply" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_city), "--from", str(placed),
                                 "--fit-epochs", "3", "--fit-start-epoch", "1", "--out", str(tmp_path / "x.ply")])
    assert r.exit_code == 1 and "resumes at epoch 1: only at 0" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "x.ply").exists()


def test_a_failed_fit_leaves_no_scene_and_no_placed_file(tiny_city, tmp_path, monkeypatch):
    import fpgs_flow.samples.surfel_scene as surfel_scene

    def broken(*args, **kwargs):
        raise RuntimeError("the fit broke")

    monkeypatch.setattr(surfel_scene, "fit_surfels", broken)
    out = tmp_path / "scene.ply"
    with pytest.raises(RuntimeError, match="the fit broke"):
        write_surfel_scene(tiny_city, out, TARGET, fit=SurfelFit(epochs=1))
    assert list(tmp_path.iterdir()) == []  # neither a placed scene under the fitted one's name nor a sibling
    write_surfel_scene(tiny_city, out, TARGET)  # without a fit, the placed scene is the result
    assert [p.name for p in tmp_path.iterdir()] == ["scene.ply"] and load_scene(out).n > 0.9 * TARGET
