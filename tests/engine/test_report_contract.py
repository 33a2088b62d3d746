"""The report obeys the stage contract: the run facts it shows (timings, host,
recorded provenance) of its upstream tasks are declared (``reads_upstream_meta``),
part of its key and handed to it by the engine, never read from the workspace."""

from __future__ import annotations

import json
import re
import textwrap
from pathlib import Path

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.workspace_contents import pipeline_status
from support.engine_pipelines import executed, make_extended_pipeline
from support.fault_injection import with_fault_injection
from support.reports import PLUGIN, REPORT_PIPELINE

#: a plugin module beside the pipeline (stage names unique in the registry)

FACTS_STAGE = """\
  - name: facts
    uses: t_facts
    inputs: {total: merge}
"""



def _facts_pipeline(folder: Path) -> Path:
    """The engine tests' tiny pipeline plus a stage that reads its upstream facts."""
    return make_extended_pipeline(folder, "report_contract_stages", PLUGIN, FACTS_STAGE)


def _meta_file(ws: Path, stage: str, label: str = "_") -> Path:
    """The ``_meta.json`` of a stage partition's newest artifact."""
    metas = list((ws / "artifacts" / stage / label).glob("*/_meta.json"))
    return max(metas, key=lambda f: json.loads(f.read_text())["finished"])


def _edit_seconds(ws: Path, stage: str, seconds: float) -> None:
    """A run-record-only fact: the artifact, its key and its outputs stay as they are."""
    f = _meta_file(ws, stage)
    meta = json.loads(f.read_text())
    meta["seconds"] = seconds
    f.write_text(json.dumps(meta, indent=1, sort_keys=True))


def _facts(ws: Path) -> dict:
    return json.loads((_meta_file(ws, "facts").parent / "facts.json").read_text())


def test_upstream_fact_edit_reruns_only_the_reader_and_it_shows_the_new_value(tmp_path):
    path = _facts_pipeline(tmp_path)
    ws = load_pipeline(path).workspace
    first = run_pipeline(load_pipeline(path))
    assert first.ok and "facts[_]" in executed(first)
    facts = _facts(ws)
    # transitive: source is upstream of merge, not a direct input of facts
    assert sorted(facts) == ["blocks[block=b000]", "blocks[block=b001]", "blocks[block=b002]", "merge[_]", "source[_]"]
    assert facts["source[_]"]["seconds"] == json.loads(_meta_file(ws, "source").read_text())["seconds"]
    assert facts["source[_]"]["host"]

    assert executed(run_pipeline(load_pipeline(path))) == []  # unchanged: nothing runs

    _edit_seconds(ws, "source", 123.5)
    plan = run_pipeline(load_pipeline(path), dry_run=True)
    assert plan.statuses["facts[_]"] == "would run" and plan.statuses["source[_]"] == "cached"
    assert plan.reasons["facts[_]"] == "upstream facts changed (source[_])"
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == ["facts[_]"]
    assert _facts(ws)["source[_]"]["seconds"] == 123.5
    assert executed(run_pipeline(load_pipeline(path))) == []
    states = {(r.stage, r.partition): r.state for r in pipeline_status(load_pipeline(path))}
    assert states[("facts", "_")] in ("done", "cached")


def test_other_stages_keys_do_not_carry_upstream_facts(tmp_path):
    path = _facts_pipeline(tmp_path)
    ws = load_pipeline(path).workspace
    run_pipeline(load_pipeline(path))
    assert "upstream_meta" not in json.loads(_meta_file(ws, "merge").read_text())["identity"]
    identity = json.loads(_meta_file(ws, "facts").read_text())["identity"]
    assert identity["upstream_meta"]["merge[_]"]["seconds"] is not None
    assert "key" not in identity["upstream_meta"]["merge[_]"]  # the keys are in identity["upstream"]


def test_a_forced_upstream_rerun_refreshes_the_reader_only(tmp_path):
    path = _facts_pipeline(tmp_path)
    ws = load_pipeline(path).workspace
    run_pipeline(load_pipeline(path))
    before = json.loads(_meta_file(ws, "merge").read_text())["finished"]
    res = run_pipeline(load_pipeline(path), force=["merge"])
    # merge keeps its key, so styled stays cached; its new run facts reach facts
    assert executed(res) == ["facts[_]", "merge[_]"]
    assert json.loads(_meta_file(ws, "merge").read_text())["finished"] > before


def test_failed_upstream_leaves_the_reader_waiting_and_resume_builds_it(tmp_path, monkeypatch):
    path = with_fault_injection(_facts_pipeline(tmp_path))
    monkeypatch.setenv("FPGS_FLOW_FAIL", "merge")
    res = run_pipeline(load_pipeline(path))
    assert res.statuses["merge[_]"] == "failed" and "facts" in res.waiting and not res.ok
    assert "facts[_]" not in res.statuses
    monkeypatch.delenv("FPGS_FLOW_FAIL")
    res = run_pipeline(load_pipeline(path), mode="resume")
    assert res.ok and "facts[_]" in executed(res)


def _report_pipeline(folder: Path) -> Path:
    (folder / "styles").mkdir(parents=True)
    (folder / "styles" / "red.png").write_bytes(b"red-image")
    (folder / "report_contract_stages.py").write_text(PLUGIN)
    path = folder / "pipeline.yaml"
    path.write_text(textwrap.dedent(REPORT_PIPELINE))
    return path


def _timing_row(html: str, stage: str) -> list[str]:
    m = re.search(rf"<tr><td>{stage}</td>(.*?)</tr>", html)
    assert m, f"no timing row for {stage}"
    return re.findall(r"<td>(.*?)</td>", m.group(1))


def test_real_report_shows_the_edited_timing_on_the_next_run(tmp_path):
    path = _report_pipeline(tmp_path)
    ws = load_pipeline(path).workspace
    # a read-only plan does not wait for upstream facts: the report would run
    plan = run_pipeline(load_pipeline(path), dry_run=True)
    assert plan.statuses["report[_]"] == "would run" and not plan.waiting
    first = run_pipeline(load_pipeline(path))
    assert first.ok, first.errors
    index = _meta_file(ws, "report").parent / "report" / "index.html"
    html = index.read_text()
    assert "3 upstream tasks" in html and "tiny-encoder-red" in html  # provenance from the facts
    assert _timing_row(html, "original")[0] == "1"

    assert executed(run_pipeline(load_pipeline(path))) == []

    _edit_seconds(ws, "original", 987.25)
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == ["report[_]"]
    assert res.reasons["report[_]"] == "upstream facts changed (original[_])"
    html = (_meta_file(ws, "report").parent / "report" / "index.html").read_text()
    assert _timing_row(html, "original")[1:3] == ["987.25", "987.25"]
    # the report reads no run record: removing them changes nothing
    for f in (ws / "runs").iterdir():
        f.unlink()
    assert executed(run_pipeline(load_pipeline(path))) == []
