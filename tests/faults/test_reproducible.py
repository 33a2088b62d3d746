"""Reproducible artifacts (issue 37, item 9): two clean runs of one pipeline,
in separate project folders (their own dataset copies: other inodes and
times) and with another thread count per task (1 and 2: what ``--workers 0``
and ``--workers 2`` differ by), write byte-identical artifact files under the
same keys. Timings and host facts live only in each artifact's _meta.json and
the run records, which are not compared.

The one exception, listed in docs/reliability.md 'Reproducible artifacts':
the report page shows the stage timings, so its key holds them
(``reads_upstream_meta``) and its index.html differs from run to run.
"""

from __future__ import annotations

import json

import pytest

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from support.closure_pipelines import WEIGHTS, artifact_files, city_project

#: stages whose key holds the run's timings (StageType.reads_upstream_meta):
#: another run gives another key, so only their files named here may differ
TIMED = {"report": {"report/index.html"}}


@pytest.mark.skipif(not WEIGHTS.is_dir(), reason="needs ../shared/weights (the style networks)")
def test_two_clean_runs_write_byte_identical_artifacts(tmp_path, tiny_city, monkeypatch):
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    runs = []
    for name, threads in (("one", 1), ("two", 2)):
        path = city_project(tmp_path / name, tiny_city, threads=threads)
        res = run_pipeline(load_pipeline(path))
        assert res.ok, res.errors
        assert not res.ids("cached")
        runs.append(artifact_files(tmp_path / name / "ws"))
    a, b = runs
    assert len(a) > 150 and set(a) == set(b)
    differ = []
    for rel in sorted(a):
        stage, _, inner = rel.split("/", 2)
        (key_a, sha_a), (key_b, sha_b) = a[rel], b[rel]
        if stage in TIMED:
            assert key_a != key_b  # its key holds the timings it shows
            if inner in TIMED[stage]:
                continue
        else:
            assert key_a == key_b, rel
        if sha_a != sha_b:
            differ.append(rel)
    assert differ == []
    # what the artifacts hold no longer: the stat memo of ingest, timings in the reports
    assert not any(rel.endswith("ingest_cache.json") for rel in a)
    for rel in a:
        if rel.endswith(".json"):
            text = (tmp_path / "one" / "ws" / "artifacts" / rel.split("/")[0] / rel.split("/")[1] / a[rel][0]
                    / rel.split("/", 2)[2]).read_text()
            keys = json.dumps(json.loads(text)) if text.strip() else ""
            assert '_seconds"' not in keys and '"seconds"' not in keys, rel
