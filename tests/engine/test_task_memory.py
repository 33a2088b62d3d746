"""Each task's resident memory (issue 34, engine/memory.py): its peak and its
start RSS are in the artifact's _meta.json and the run record, and in no key
or digest."""

from __future__ import annotations

import json
import threading

import pytest

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.memory import PeakRSS
from fpgs_flow.engine.runrecord import latest_record
from fpgs_flow.engine.workspace_contents import pipeline_status
from support.engine_pipelines import make_extended_pipeline

MB = 1_000_000

PLUGIN = '''
import json, time
import numpy as np
from fpgs_flow.engine import StageContext, StageParams, stage


class HoldParams(StageParams):
    mb: int = 0


@stage("t_hold", version="1", params=HoldParams, inputs=["total"], outputs=["held.json"])
def t_hold(ctx: StageContext) -> None:
    """Fills ``mb`` MB, holds it a moment and frees it (0: allocates nothing)."""
    if ctx.params.mb:
        block = np.ones(ctx.params.mb * 1_000_000, dtype=np.uint8)
        time.sleep(0.3)
        del block
    ctx.output("held.json").write_text(json.dumps({"mb": ctx.params.mb}))
'''

STAGES = """\
  - name: big
    uses: t_hold
    inputs: {total: merge}
    params: {mb: 200}
  - name: small
    uses: t_hold
    inputs: {total: merge}
"""


def _meta(ws, stage: str) -> dict:
    return json.loads(next((ws / "artifacts" / stage).glob("*/*/_meta.json")).read_text())


@pytest.fixture
def pipeline(tmp_path):
    return make_extended_pipeline(tmp_path, "hold_stages", PLUGIN, STAGES)


def test_peak_memory_of_a_task_is_recorded_and_keyed_by_nothing(pipeline):
    p = load_pipeline(pipeline)
    assert run_pipeline(p).ok
    big, small = _meta(p.workspace, "big"), _meta(p.workspace, "small")
    b, s = big["memory"], small["memory"]
    assert b["peak_rss_bytes"] >= b["start_rss_bytes"] + 150 * MB, b  # the 200 MB it held
    assert s["peak_rss_bytes"] - s["start_rss_bytes"] < 50 * MB, s
    assert "memory" not in json.dumps(big["identity"])
    entry = latest_record(p.workspace)["tasks"]["big[_]"]
    assert entry["memory"] == b
    rows = {r.stage: r for r in pipeline_status(load_pipeline(pipeline))}
    assert rows["big"].peak_rss_bytes == b["peak_rss_bytes"]

    # built again, with another memory figure: the same key and digest
    again = run_pipeline(load_pipeline(pipeline), force=["big", "small"])
    assert sorted(again.ids("executed")) == ["big[_]", "small[_]"]
    for stage, before in (("big", big), ("small", small)):
        after = _meta(p.workspace, stage)
        assert (after["key"], after["outputs_digest"]) == (before["key"], before["outputs_digest"])


def test_the_sampler_stops_when_the_block_raises():
    with pytest.raises(RuntimeError), PeakRSS(interval=0.01) as m:
        raise RuntimeError("stage failed")
    assert m._thread is not None and not m._thread.is_alive()
    assert not any(t.name == "fpgs-flow-peak-rss" for t in threading.enumerate())
    d = m.as_dict()
    assert d["peak_rss_bytes"] >= max(d["start_rss_bytes"], d["end_rss_bytes"]) > 0


def test_memory_held_over_a_sample_is_seen():
    with PeakRSS(interval=0.02) as m:
        block = bytearray(100 * MB)  # zero pages are not resident until written
        block[::4096] = b"\x01" * len(block[::4096])
        threading.Event().wait(0.1)
        del block
    assert m.peak_rss - m.start_rss >= 90 * MB, m.as_dict()
