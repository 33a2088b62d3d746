"""Blocks through the engine on the synthetic city (tiny): partition ->
per-block reconstruction (one cached task per block) -> merge; a failed
block is redone alone by resume."""

from __future__ import annotations

import json

import numpy as np

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.workspace_contents import pipeline_status
from fpgs_flow.samples.city_pipelines import block_stages, city_manifest, pipeline_head
from support.fault_injection import with_fault_injection

PIPELINE = pipeline_head() + block_stages("iterations: 30, densify_from: 10, densify_every: 10, sh_degree: 1", grid="[2, 2]")


def write_pipeline(folder, city_root):
    (folder / "city.yaml").write_text(city_manifest(city_root))
    (folder / "pipeline.yaml").write_text(PIPELINE)
    return folder / "pipeline.yaml"


def test_failed_block_is_resumed_alone_and_merge_is_seamless(tmp_path, tiny_city):
    from fpgs_flow.blocks.manifest import read_blocks
    from fpgs_flow.gaussians.store import GaussianStore

    path = with_fault_injection(write_pipeline(tmp_path, tiny_city))
    import os

    os.environ["FPGS_FLOW_FAIL"] = "reconstruct[block=b002]"
    try:
        res = run_pipeline(load_pipeline(path))
    finally:
        del os.environ["FPGS_FLOW_FAIL"]
    assert res.statuses["reconstruct[block=b002]"] == "failed"
    assert sorted(res.ids("executed")) == [
        "ingest[_]", "partition[_]", "reconstruct[block=b000]", "reconstruct[block=b001]", "reconstruct[block=b003]",
    ]
    assert res.statuses["merge[_]"] == "skipped"
    rows = {(r.stage, r.partition): r for r in pipeline_status(load_pipeline(path))}
    assert rows[("reconstruct", "block=b002")].state == "failed"
    assert "injected failure" in rows[("reconstruct", "block=b002")].detail

    res = run_pipeline(load_pipeline(path), mode="resume")
    assert res.ok
    assert sorted(res.ids("executed")) == ["merge[_]", "reconstruct[block=b002]"]

    p = load_pipeline(path)
    merge_dir = next((p.workspace / "artifacts" / "merge" / "_").iterdir())
    layout = read_blocks(next((p.workspace / "artifacts" / "partition" / "_").iterdir()) / "blocks")
    merged = GaussianStore.open(merge_dir / "store")
    data = merged.read(["means", "block_id"])
    # every Gaussian lies in its own block's core, once
    assert np.array_equal(layout.assign_core(data["means"]), data["block_id"])
    stats = json.loads((merge_dir / "merge.json").read_text())
    assert merged.n == sum(v["kept"] for v in stats.values())
    assert set(np.unique(data["block_id"])) == {0, 1, 2, 3}


# The same blocks, fine-tuned from a global prior (an unpartitioned reconstruct)
PRIOR_PIPELINE = pipeline_head() + block_stages(
    "iterations: 8, densify_from: 100, sh_degree: 1, sh_increase_every: 1000", grid="[2, 2]",
    prior="iterations: 30, densify_from: 10, densify_every: 10, sh_degree: 1, sh_increase_every: 10, sky_points: 100")


def test_blocks_fine_tune_a_global_prior(tmp_path, tiny_city):
    import os

    from fpgs_flow.gaussians.store import GaussianStore

    path = write_pipeline(tmp_path, tiny_city)
    path.write_text(PRIOR_PIPELINE)
    with_fault_injection(path)
    os.environ["FPGS_FLOW_FAIL"] = "reconstruct[block=b001]"
    try:
        res = run_pipeline(load_pipeline(path))
    finally:
        del os.environ["FPGS_FLOW_FAIL"]
    assert res.statuses["reconstruct[block=b001]"] == "failed" and res.statuses["prior[_]"] == "executed"
    # the resume redoes the failed block and the merge, not the prior
    res = run_pipeline(load_pipeline(path), mode="resume")
    assert res.ok, res.errors
    assert sorted(res.ids("executed")) == ["merge[_]", "reconstruct[block=b001]"]
    p = load_pipeline(path)
    art = p.workspace / "artifacts"
    prior = GaussianStore.open(next((art / "prior" / "_").iterdir()) / "store")
    kept = 0
    for block_dir in sorted((art / "reconstruct").iterdir()):
        out = next(block_dir.iterdir())
        m = json.loads((out / "metrics.json").read_text())
        attrs = GaussianStore.open(out / "store").attrs
        assert m["prior_iterations"] == 30 and attrs["trained_iterations"] == 38
        assert attrs["active_sh_degree"] == 1  # the prior's degree, not restarted at 0
        assert 0 < m["initial_gaussians"] < prior.n  # its own part of the prior (and the sky)
        kept += m["initial_gaussians"]
    assert kept > prior.n  # blocks overlap by their margins and all see the sky
    merged = GaussianStore.open(next((art / "merge" / "_").iterdir()) / "store")
    # no densification or pruning: the merge holds each prior Gaussian about once (a few
    # near a core edge may cross it while fine-tuned, and be dropped or kept twice)
    assert abs(merged.n - prior.n) <= 0.02 * prior.n, (merged.n, prior.n)
