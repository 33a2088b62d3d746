"""An average lift in view parts (``lift_views`` per chunk, each view
rendered once) reduced per block by ``lift`` equals the lift of every view at
once, and bad inputs are refused in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpgs_flow.engine import StageError
from fpgs_flow.gaussians.spatial import sort_spatially
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.semantics.lift_store import (
    LiftSums,
    lift_average_store,
    lift_from_sums,
    lift_sums_store,
)
from fpgs_flow.semantics.lifting import ListViews
from stages.lift import LiftParams, lift
from stages.lift_views import LiftViewsParams, lift_views
from support.semantic_scenes import ctx_for
from support.walls import long_wall, wall_cameras


def _indexed(tmp_path, name="indexed"):
    g, _ = long_wall()
    g.to_store(tmp_path / f"{name}_src", chunk_rows=64)
    return sort_spatially(GaussianStore.open(tmp_path / f"{name}_src"), tmp_path / name,
                          block_of=lambda m: (m[:, 0] > 0).astype(np.int32))


def test_sums_of_view_parts_equal_the_whole_lift(tmp_path):
    indexed = _indexed(tmp_path)
    cams = wall_cameras(7)
    rng = np.random.default_rng(3)
    maps = [rng.normal(size=(36, 48, 4)).astype(np.float32) for _ in cams]
    whole = lift_average_store(indexed, ListViews(cams, maps))
    parts = [lift_sums_store(indexed, ListViews(cams[i:j], maps[i:j])) for i, j in ((0, 3), (3, 5), (5, 7))]
    for k, part in enumerate(parts):  # saved and reopened memory-mapped, as the stages pass them
        part.save(tmp_path / f"part{k}")
    parts = [LiftSums.open(tmp_path / f"part{k}") for k in range(3)]
    assert all(0 < len(p.rows) < indexed.n for p in parts)  # each part reaches only some rows
    joined = lift_from_sums(parts, (0, indexed.n))
    np.testing.assert_allclose(joined.latents.numpy(), whole.latents.numpy(), atol=1e-6)
    np.testing.assert_allclose(joined.weight.numpy(), whole.weight.numpy(), rtol=1e-9)
    assert joined.views_used == whole.views_used == len(cams)
    a, b = indexed.attrs["block_rows"]["1"]  # one block's rows from the same parts
    block = lift_from_sums(parts, (a, b))
    np.testing.assert_allclose(block.latents.numpy(), whole.latents.numpy()[a:b], atol=1e-6)
    # views that see nothing give empty sums of the right width
    away = lift_sums_store(indexed, ListViews([cams[0].__class__.look_at([0, 0, 50], [0, 0, 100], width=48, height=36,
                                                                         fov_x_deg=60)], maps[:1]))
    assert len(away.rows) == 0 and away.num.shape == (0, 4) and away.views_used == 0
    with pytest.raises(ValueError, match="one store"):
        lift_from_sums([parts[0], LiftSums(np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0), 5, 0)], (0, 5))


def test_lift_views_chunks_then_block_lift_equal_whole_lift(wall_chain, tmp_path):  # noqa: F811
    tmp, man = wall_chain
    common = {"manifest": man, "features": tmp / "features", "autoencoder": tmp / "ae"}
    src = GaussianStore.open(tmp / "scene")
    indexed = sort_spatially(src, tmp_path / "indexed", block_of=lambda m: (m[:, 0] > 0).astype(np.int32))
    indexed = GaussianStore.open(tmp_path / "indexed", "r+")
    blocks = {"b000": indexed.attrs["block_rows"]["0"], "b001": indexed.attrs["block_rows"]["1"]}
    indexed.update_attrs(block_rows=blocks)
    ref = ctx_for("lift", LiftParams(method="average", debug=False), {"gaussians": tmp_path / "indexed", **common},
                  tmp_path / "lift_ref")
    lift(ref)
    whole = GaussianStore.open(tmp_path / "lift_ref" / "store").read(["latents", "semantic_weight"])
    sums = {}
    for c in ("c000of003", "c001of003", "c002of003"):
        ctx = ctx_for("lift_views", LiftViewsParams(), {"gaussians": tmp_path / "indexed", **common}, tmp_path / c)
        ctx.partition = {"chunk": c}
        lift_views(ctx)
        sums[f"chunk={c}"] = tmp_path / c / "sums"
    views = [json.loads((tmp_path / c / "report.json").read_text())["views"] for c in ("c000of003", "c001of003", "c002of003")]
    n_train = json.loads((tmp_path / "lift_ref" / "report.json").read_text())["views"]
    assert sum(views) == n_train and max(views) - min(views) <= 1  # the training views, in near-equal parts
    for label, (a, b) in blocks.items():
        ctx = ctx_for("lift", LiftParams(method="average", debug=False),
                      {"gaussians": tmp_path / "indexed", **common, "sums": sums}, tmp_path / f"lift_{label}")
        ctx.partition = {"block": label}
        lift(ctx)
        rep = json.loads((tmp_path / f"lift_{label}" / "report.json").read_text())
        assert rep["from_view_sums"] and rep["rows"] == [a, b]
        got = GaussianStore.open(tmp_path / f"lift_{label}" / "store").read(["latents", "semantic_weight"])
        assert np.abs(got["latents"] - whole["latents"][a:b]).max() <= 1e-4
        np.testing.assert_allclose(got["semantic_weight"], whole["semantic_weight"][a:b], rtol=1e-5, atol=1e-7)


def test_lift_views_refuses_unindexed_scene_and_sums_of_another_store(wall_chain, tmp_path):  # noqa: F811
    tmp, man = wall_chain
    common = {"manifest": man, "features": tmp / "features", "autoencoder": tmp / "ae"}
    with pytest.raises(StageError, match="index_scene"):
        lift_views(ctx_for("lift_views", LiftViewsParams(), {"gaussians": tmp / "scene", **common}, tmp_path / "lv"))
    LiftSums(np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0), 7, 0).save(tmp_path / "other")
    ctx = ctx_for("lift", LiftParams(method="average", debug=False),
                  {"gaussians": tmp / "scene", **common, "sums": tmp_path / "other"}, tmp_path / "lift_other")
    with pytest.raises(StageError, match="store of 7 rows"):
        lift(ctx)
