"""Lifting out of core: a spatially indexed scene lifted view by view from
what each view reads, and block by block (index_scene -> lift per block ->
merge), equals the in-memory lift of the whole scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpgs_flow.gaussians.spatial import sort_spatially
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.visible import read_view
from fpgs_flow.semantics.lift_store import lift_average_store
from fpgs_flow.semantics.lifting import ListViews, lift_average
from stages.lift import LiftParams, lift
from support.semantic_scenes import ctx_for
from support.walls import long_wall, wall_cameras


def by_position(store: GaussianStore) -> dict[str, np.ndarray]:
    """Rows ordered by their mean, so stores in different row orders compare."""
    d = store.read()
    order = np.lexsort(d["means"].T[::-1])
    return {k: v[order] for k, v in d.items()}


def test_streamed_average_equals_in_memory(tmp_path):
    g, cls = long_wall()
    cams = wall_cameras()
    rng = np.random.default_rng(0)
    maps = [rng.normal(size=(36, 48, 4)).astype(np.float32) for _ in cams]
    views = ListViews(cams, maps)
    whole = lift_average(g, views)
    g.to_store(tmp_path / "scene", chunk_rows=64)
    src = GaussianStore.open(tmp_path / "scene")
    indexed = sort_spatially(src, tmp_path / "indexed", block_of=lambda m: (m[:, 0] > 0).astype(np.int32))
    streamed = lift_average_store(indexed, views)
    rows = indexed.read(["means"])["means"]
    # map each indexed row back to its original row (means are unique)
    lookup = {tuple(m): i for i, m in enumerate(g.means.numpy())}
    orig = np.array([lookup[tuple(m)] for m in rows])
    # float32 renders of the same Gaussians in another order: equal to rounding
    np.testing.assert_allclose(streamed.weight.numpy(), whole.weight.numpy()[orig], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(streamed.latents.numpy(), whole.latents.numpy()[orig], atol=1e-5)
    # one block's rows alone, from the views that see them
    a, b = indexed.attrs["block_rows"]["1"]
    part = lift_average_store(indexed, views, rows=(a, b))
    np.testing.assert_allclose(part.latents.numpy(), streamed.latents.numpy()[a:b], atol=1e-6)
    assert part.views_used < len(cams)  # views that miss the block are not rendered
    # a view reads less than the scene and draws what it reads
    vg = read_view(indexed, cams[0])
    assert vg.gaussians.n < indexed.n and vg.bytes_read <= 3 * vg.bytes_drawn




def test_lift_per_block_then_merge_equals_whole_lift(wall_chain):
    from fpgs_flow.blocks.merge import merge_block_stores

    tmp, man = wall_chain
    common = {"manifest": man, "features": tmp / "features", "autoencoder": tmp / "ae"}
    lift(ctx_for("lift", LiftParams(method="average"), {"gaussians": tmp / "scene", **common}, tmp / "lift_whole"))
    src = GaussianStore.open(tmp / "scene")
    indexed = sort_spatially(src, tmp / "indexed", block_of=lambda m: (m[:, 0] > 0).astype(np.int32))
    indexed = GaussianStore.open(tmp / "indexed", "r+")
    indexed.update_attrs(block_rows={"b000": indexed.attrs["block_rows"]["0"], "b001": indexed.attrs["block_rows"]["1"]})
    parts = {}
    for label in ("b000", "b001"):
        ctx = ctx_for("lift", LiftParams(method="average"), {"gaussians": tmp / "indexed", **common}, tmp / f"lift_{label}")
        ctx.partition = {"block": label}
        lift(ctx)
        parts[label] = tmp / f"lift_{label}" / "store"
        rep = json.loads((tmp / f"lift_{label}" / "report.json").read_text())
        assert rep["streamed"] and rep["rows"] == indexed.attrs["block_rows"][label]

    class TwoBlocks:  # the layout merge crops with: block = sign of x
        blocks = [type("B", (), {"block_id": "b000", "index": 0})(), type("B", (), {"block_id": "b001", "index": 1})()]

        @staticmethod
        def assign_core(xyz):
            return (xyz[:, 0] > 0).astype(np.int64)

    merge_block_stores(TwoBlocks(), parts, tmp / "merged")
    merged, whole = by_position(GaussianStore.open(tmp / "merged")), by_position(GaussianStore.open(tmp / "lift_whole" / "store"))
    assert merged["latents"].shape == whole["latents"].shape
    assert np.abs(merged["latents"] - whole["latents"]).max() <= 1e-4
    np.testing.assert_allclose(merged["semantic_weight"], whole["semantic_weight"], rtol=1e-5, atol=1e-7)


def test_block_lift_of_unindexed_scene_is_refused(wall_chain):
    from fpgs_flow.engine import StageError

    tmp, man = wall_chain
    src = GaussianStore.open(tmp / "scene")
    src.copy_to(tmp / "blocky")
    GaussianStore.open(tmp / "blocky", "r+").update_attrs(block_rows={"b000": [0, 10]})
    ctx = ctx_for("lift", LiftParams(method="distill", iterations=2), {"gaussians": tmp / "blocky", "manifest": man,
                  "features": tmp / "features", "autoencoder": tmp / "ae"}, tmp / "lift_refused")
    ctx.partition = {"block": "b000"}
    with pytest.raises(StageError, match="index_scene"):
        lift(ctx)
