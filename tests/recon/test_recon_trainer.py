"""3DGS training pieces: losses, densification, training, resume, stage."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from fpgs_flow.blocks.manifest import read_block_cameras
from fpgs_flow.engine import StageContext, StageError
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.tensors import GaussianTensors
from fpgs_flow.recon.init import gaussians_from_points, random_points
from fpgs_flow.recon.losses import photometric_loss, psnr, ssim
from fpgs_flow.recon.toy import write_toy_manifest
from fpgs_flow.recon.trainer import (
    GaussianModel,
    TrainConfig,
    evaluate,
    state_path_for,
    train,
)
from fpgs_flow.recon.views import load_points, load_views, scene_extent


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_manifest(tmp_path_factory.mktemp("toy"), n_views=12, width=32, height=24)


def test_losses():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(20, 24, 3, generator=g)
    assert abs(float(ssim(a, a)) - 1.0) < 1e-6
    b = (a + 0.1 * torch.randn(a.shape, generator=g)).clamp(0, 1)
    assert float(ssim(a, b)) < 0.97
    assert float(photometric_loss(a, a)) < 1e-6 < float(photometric_loss(a, b))
    assert abs(psnr(torch.full((4, 4, 3), 0.5), torch.full((4, 4, 3), 0.6)) - 20.0) < 1e-4


def test_init_from_points_uses_neighbour_distance():
    xyz = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]], float)
    rgb = np.full((5, 3), 255, np.uint8)
    g = gaussians_from_points(xyz, rgb, sh_degree=2)
    assert g.sh.shape == (5, 9, 3) and torch.all(g.sh[:, 1:] == 0)
    assert abs(float(g.log_scales[0, 0]) - 0.0) < 1e-6  # 3 neighbours at distance 1
    assert abs(float(torch.sigmoid(g.opacity_logits[0])) - 0.1) < 1e-6
    assert torch.allclose(0.28209479177387814 * g.sh[:, 0] + 0.5, torch.ones(5, 3))
    pts, cols = random_points(100, [0, 0, 0], [1, 2, 3], seed=1)
    assert pts.shape == (100, 3) and np.all(pts <= [1, 2, 3]) and cols.dtype == np.uint8
    with pytest.raises(ValueError):
        gaussians_from_points(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))


def test_densify_clone_split_prune():
    n = 6
    g = GaussianTensors(torch.zeros(n, 3), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                        torch.log(torch.tensor([[0.001] * 3, [0.001] * 3, [0.5] * 3, [0.5] * 3, [0.001] * 3, [0.001] * 3])),
                        torch.logit(torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.001])), torch.zeros(n, 1, 3))
    cfg = TrainConfig(sh_degree=0)
    m = GaussianModel(g, cfg, extent=1.0)
    m.grad_accum = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    m.denom = torch.ones(n)
    m.densify_and_prune(torch.Generator().manual_seed(0), None)
    # 0 cloned (+1), 2 split into 2 (-1 +2), 5 pruned (opacity 0.001 < 0.005): 6 + 1 + 1 - 1 = 7
    assert m.n == 7
    scales = torch.exp(m.params["log_scales"]).max(1).values
    assert int((torch.isclose(scales, torch.tensor(0.5 / 1.6))).sum()) == 2
    assert len(m.opt.param_groups) == 6 and all(gr["params"][0] is m.params[gr["name"]] for gr in m.opt.param_groups)


def test_views_and_points(toy):
    train_v = load_views(toy, "train")
    test_v = load_views(toy, "test", scale=0.5)
    assert len(train_v) == 9 and len(test_v) == 3
    assert train_v[0].image.shape == (24, 32, 3) and test_v[0].image.shape == (12, 16, 3)
    assert test_v[0].camera.width == 16
    assert load_points(toy, "seq0")[0].shape == (300, 3)
    assert load_points(toy, "other") is None
    _, extent = scene_extent([v.camera for v in train_v])
    assert 3.5 < extent < 4.5


def _cfg(**kw):
    base = dict(iterations=30, sh_degree=1, sh_increase_every=10, densify_from=5, densify_every=5,
                densify_until=25, opacity_reset_every=0, checkpoint_every=0)
    base.update(kw)
    return TrainConfig(**base)


def test_training_improves_and_is_deterministic(toy):
    views = load_views(toy, "train")
    xyz, rgb = load_points(toy)
    init = gaussians_from_points(xyz, rgb, sh_degree=1)
    _, extent = scene_extent([v.camera for v in views])
    before = evaluate(init, views)["psnr"]
    r1 = train(views, init, _cfg(), extent)
    r2 = train(views, init, _cfg(), extent)
    after = evaluate(r1.gaussians, views)["psnr"]
    assert after > before + 1.0, (before, after)
    assert r1.n_gaussians != init.n  # densification changed the set
    assert torch.equal(r1.gaussians.means, r2.gaussians.means) and torch.equal(r1.gaussians.sh, r2.gaussians.sh)


def test_resume_from_checkpoint_matches_uninterrupted(toy, tmp_path):
    views = load_views(toy, "train")
    xyz, rgb = load_points(toy)
    init = gaussians_from_points(xyz, rgb, sh_degree=1)
    full = train(views, init, _cfg(iterations=20), 4.0)
    ck = tmp_path / "ck"
    part = train(views, init, _cfg(iterations=20, checkpoint_every=10, time_budget_s=1e-9), 4.0, checkpoint_path=ck)
    assert part.iterations == 1  # "interrupted" right after the first iteration
    st = GaussianStore.open(ck)
    assert st.attrs["iteration"] == 1 and not st.attrs["complete"] and state_path_for(ck).is_file()
    resumed = train(views, init, _cfg(iterations=20, checkpoint_every=10), 4.0, checkpoint_path=ck)
    assert resumed.resumed_from == 1 and resumed.iterations == 20
    assert torch.equal(resumed.gaussians.means, full.gaussians.means)
    assert torch.equal(resumed.gaussians.opacity_logits, full.gaussians.opacity_logits)
    st = GaussianStore.open(ck)
    assert st.attrs["complete"] and not state_path_for(ck).exists()
    again = train(views, init, _cfg(iterations=20), 4.0, checkpoint_path=ck)  # finished: no retraining
    assert again.seconds == 0.0 and torch.equal(again.gaussians.means, full.gaussians.means)


def test_fine_tuning_continues_the_prior_schedule(toy, tmp_path):
    views = load_views(toy, "train")
    xyz, rgb = load_points(toy)
    prior = train(views, gaussians_from_points(xyz, rgb, sh_degree=1), _cfg(iterations=20), 4.0).gaussians
    steps = {}
    for offset in (0, 5000):
        cfg = _cfg(iterations=10, densify_from=100, sh_increase_every=1000, schedule_offset=offset,
                   initial_sh_degree=1)
        r = train(views, prior, cfg, 4.0, checkpoint_path=tmp_path / f"ft{offset}")
        steps[offset] = float((r.gaussians.means - prior.means).norm(dim=1).mean())
        attrs = GaussianStore.open(tmp_path / f"ft{offset}").attrs
        assert attrs["trained_iterations"] == offset + 10
        # the prior's degree is kept, although sh_increase_every alone would still render degree 0
        assert attrs["active_sh_degree"] == 1
    # late in a long schedule the positions move at a small fraction of the initial rate
    assert steps[5000] < 0.2 * steps[0], steps


def _ctx(params, inputs, out, partition=None):
    out.mkdir(parents=True, exist_ok=True)
    return StageContext(stage_name="reconstruct", params=params, inputs=inputs, out_dir=out,
                        partition=partition or {})


def test_reconstruct_stage(toy, tmp_path):
    import stages.reconstruct as rs

    p = rs.ReconstructParams(iterations=20, sh_degree=1, densify_from=5, densify_every=5, densify_until=15,
                             opacity_reset_every=0, checkpoint_every=10, sh_increase_every=10)
    ctx = _ctx(p, {"manifest": toy}, tmp_path / "out", {"sequence": "seq0"})
    rs.reconstruct(ctx)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["n_test_views"] == 3 and m["iterations"] == 20 and m["psnr_test"] > 15
    assert ctx._extra_meta["psnr_test"] == m["psnr_test"]
    s = GaussianStore.open(tmp_path / "out" / "store")
    assert s.n == m["n_gaussians"] and s.sh_degree == 1 and s.attrs["complete"]


def test_reconstruct_stage_block_partition(toy, tmp_path):
    import stages.reconstruct as rs

    pq.write_table(pa.table({"block_id": ["b000", "b001"],
                             "frame_ids": [["v001", "v002", "v003", "v004"], ["v005"]],
                             "bounds": [[-3, -3, -3, 3, 3, 3], [0, 0, 0, 1, 1, 1]]}), tmp_path / "blocks.parquet")
    assert read_block_cameras(tmp_path).block("b000").frame_ids == ["v001", "v002", "v003", "v004"]
    p = rs.ReconstructParams(iterations=5, sh_degree=0, densify_from=100, checkpoint_every=0)
    ctx = _ctx(p, {"manifest": toy, "blocks": tmp_path}, tmp_path / "out", {"block": "b000"})
    rs.reconstruct(ctx)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["n_train_views"] == 3 and m["n_test_views"] == 1  # v004 is a test view
    with pytest.raises(StageError, match="no block 'b009'"):
        rs.reconstruct(_ctx(p, {"manifest": toy, "blocks": tmp_path}, tmp_path / "o2", {"block": "b009"}))
    with pytest.raises(StageError, match="needs the 'blocks' input"):
        rs.reconstruct(_ctx(p, {"manifest": toy}, tmp_path / "o3", {"block": "b000"}))


def test_reconstruct_block_fine_tunes_its_part_of_a_prior(toy, tmp_path):
    import stages.reconstruct as rs

    pq.write_table(pa.table({"block_id": ["b000", "b001"],
                             "frame_ids": [["v001", "v002", "v003", "v005"], ["v006", "v007"]],
                             "bounds": [[-3, -3, -3, 0, 3, 3], [0, -3, -3, 3, 3, 3]]}), tmp_path / "blocks.parquet")
    xyz, rgb = load_points(toy)
    far = np.array([[50.0, 0.0, 0.0], [0.0, 0.0, -60.0]])  # beyond every block: sky, far background
    prior = gaussians_from_points(np.concatenate([xyz, far]), np.concatenate([rgb, rgb[:2]]), sh_degree=1)
    prior.to_store(tmp_path / "prior", attrs={"iteration": 700, "complete": True, "active_sh_degree": 1})
    p = rs.ReconstructParams(iterations=4, sh_degree=1, densify_from=100, checkpoint_every=0, sky_points=500)
    ctx = _ctx(p, {"manifest": toy, "blocks": tmp_path, "prior": tmp_path / "prior"}, tmp_path / "out",
               {"block": "b000"})
    rs.reconstruct(ctx)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    pts = np.concatenate([xyz, far])
    expected = int(((pts[:, 0] <= 0) & (np.abs(pts) <= 3).all(1)).sum()) + 2  # its box + the two far ones
    assert 0 < expected - 2 < len(xyz)
    # no sky points or point init: exactly the prior's Gaussians of this block, no densification
    assert m["initial_gaussians"] == expected == m["n_gaussians"] and m["prior_iterations"] == 700
    assert GaussianStore.open(tmp_path / "out" / "store").attrs["trained_iterations"] == 704
    unfinished = tmp_path / "unfinished"
    prior.to_store(unfinished, attrs={"iteration": 3, "complete": False})
    with pytest.raises(StageError, match="unfinished training checkpoint"):
        rs.reconstruct(_ctx(p, {"manifest": toy, "blocks": tmp_path, "prior": unfinished}, tmp_path / "o2",
                            {"block": "b000"}))
    with pytest.raises(StageError, match="prior .*missing"):
        rs.reconstruct(_ctx(p, {"manifest": toy, "blocks": tmp_path, "prior": tmp_path / "missing"},
                            tmp_path / "o3", {"block": "b000"}))


def test_cli_render(toy, tmp_path):
    from fpgs_flow.cli.app import app
    from fpgs_flow.recon.toy import toy_scene

    toy_scene().to_store(tmp_path / "scene")
    r = CliRunner().invoke(app, ["render", "--scene", str(tmp_path / "scene"), "--manifest", str(toy),
                                 "--frames", "v001,v002", "--out", str(tmp_path / "png"), "--depth"])
    assert r.exit_code == 0, r.output
    import cv2
    img = cv2.imread(str(tmp_path / "png" / "v001.png"))
    ref = cv2.imread(str(toy.parent / "images" / "v001.png"))
    assert img.shape == (24, 32, 3) and np.abs(img.astype(int) - ref.astype(int)).max() <= 1
    assert (tmp_path / "png" / "v002_depth.png").is_file()
    r = CliRunner().invoke(app, ["render", "--scene", str(tmp_path / "scene"), "--manifest", str(toy),
                                 "--frames", "nope", "--out", str(tmp_path / "png")])
    assert r.exit_code == 1 and "unknown frame id" in r.output
