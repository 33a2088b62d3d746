"""Engine behaviour on the small stages of tests/support/engine_stages.py: caching,
invalidation, failure isolation, resume, kill -9, validation, locking."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.lock import WorkspaceLock, WorkspaceLocked
from fpgs_flow.engine.runrecord import latest_record, new_run_id
from fpgs_flow.engine.workspace_contents import clean_workspace, pipeline_status
from support.engine_pipelines import (
    HERE,
    REPO,
    artifact_digests,
    executed,
    make_pipeline,
)
from support.fault_injection import with_fault_injection

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]











def test_second_run_executes_nothing(tmp_path):
    p = load_pipeline(make_pipeline(tmp_path))
    first = run_pipeline(p)
    assert first.ok
    assert len(executed(first)) == 1 + 3 + 1 + 2
    total = json.loads(next((p.workspace / "artifacts" / "merge").glob("*/*/total.json")).read_text())
    assert total["total"] == (1 + 2 + 3) * 2
    second = run_pipeline(load_pipeline(p.path))
    assert executed(second) == []
    assert len(second.ids("cached")) == 7


def test_param_change_reruns_stage_and_downstream_only(tmp_path):
    path = make_pipeline(tmp_path)
    run_pipeline(load_pipeline(path))
    make_pipeline(tmp_path, scale=5)
    plan = run_pipeline(load_pipeline(path), dry_run=True)
    assert plan.reasons["blocks[block=b000]"] == "params changed (scale)"
    assert plan.statuses["source[_]"] == "cached"
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == sorted(
        ["blocks[block=b000]", "blocks[block=b001]", "blocks[block=b002]", "merge[_]", "styled[style=blue]", "styled[style=red]"]
    )
    assert res.reasons["merge[_]"] == "upstream changed (blocks)"


def test_style_file_change_reruns_that_style_only(tmp_path):
    path = make_pipeline(tmp_path)
    run_pipeline(load_pipeline(path))
    (tmp_path / "styles" / "red.png").write_bytes(b"another red image")
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == ["styled[style=red]"]
    assert res.reasons["styled[style=red]"].startswith("input changed (red.png")
    (tmp_path / "styles" / "green.png").write_bytes(b"g")
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == ["styled[style=green]"]


def test_failure_is_isolated_and_resume_reruns_only_it(tmp_path, monkeypatch):
    path = with_fault_injection(make_pipeline(tmp_path))
    monkeypatch.setenv("FPGS_FLOW_FAIL", "blocks[block=b001]")
    res = run_pipeline(load_pipeline(path))
    assert res.statuses["blocks[block=b001]"] == "failed"
    assert "injected failure" in res.errors["blocks[block=b001]"]
    assert res.statuses["blocks[block=b000]"] == "executed"
    assert res.statuses["blocks[block=b002]"] == "executed"
    assert res.statuses["merge[_]"] == "skipped"
    assert not res.ok
    rows = {(r.stage, r.partition): r for r in pipeline_status(load_pipeline(path))}
    assert rows[("blocks", "block=b001")].state == "failed"
    assert "injected failure" in rows[("blocks", "block=b001")].detail
    assert rows[("blocks", "block=b000")].state == "done"

    monkeypatch.delenv("FPGS_FLOW_FAIL")
    res = run_pipeline(load_pipeline(path), mode="resume")
    assert res.ok
    assert executed(res) == ["blocks[block=b001]", "merge[_]", "styled[style=blue]", "styled[style=red]"]
    record = latest_record(load_pipeline(path).workspace)
    assert record["mode"] == "resume"
    assert {k for k, v in record["tasks"].items() if v["status"] == "executed"} == set(executed(res))


def test_failed_publisher_skips_its_partitioned_downstream(tmp_path, monkeypatch):
    path = with_fault_injection(make_pipeline(tmp_path))
    monkeypatch.setenv("FPGS_FLOW_FAIL", "source")
    res = run_pipeline(load_pipeline(path))
    assert res.statuses["source[_]"] == "failed"
    assert "blocks" in res.waiting and "merge" in res.waiting
    assert not res.ok


def test_force_reexecutes_one_stage(tmp_path):
    path = make_pipeline(tmp_path)
    run_pipeline(load_pipeline(path))
    before = artifact_digests(load_pipeline(path).workspace)
    res = run_pipeline(load_pipeline(path), force=["merge"])
    assert executed(res) == ["merge[_]"]
    assert res.reasons["merge[_]"] == "forced"
    assert artifact_digests(load_pipeline(path).workspace) == before


def test_kill9_then_resume_matches_clean_run(tmp_path):
    clean = make_pipeline(tmp_path / "clean", steps=3, sleep=0.3)
    run_pipeline(load_pipeline(clean))
    expected = artifact_digests(tmp_path / "clean" / "ws")

    killed = make_pipeline(tmp_path / "killed", steps=3, sleep=0.3)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        FPGS + ["run", str(killed), "--no-progress"], env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    ws = tmp_path / "killed" / "ws"
    deadline = time.time() + 60
    # kill once a block task has written a partial file into its temporary folder
    while time.time() < deadline:
        if list(ws.glob("artifacts/blocks/*/.tmp-*/step0.txt")):
            break
        time.sleep(0.02)
    else:
        proc.kill()
        pytest.fail("the run never reached a block task")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert artifact_digests(ws) != expected  # it really was interrupted
    assert list(ws.glob("artifacts/blocks/*/.tmp-*"))  # and left a partial folder
    out = subprocess.run(FPGS + ["resume", str(killed), "--no-progress"], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert artifact_digests(ws) == expected
    assert not list(ws.glob("artifacts/*/*/.tmp-*"))


def test_cli_second_run_is_fast_and_executes_nothing(tmp_path):
    path = make_pipeline(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    first = subprocess.run(FPGS + ["run", str(path), "--no-progress"], env=env, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    t0 = time.perf_counter()
    second = subprocess.run(FPGS + ["run", str(path), "--no-progress"], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    assert second.returncode == 0, second.stderr
    assert "0 executed, 7 cached" in second.stderr
    # not a benchmark: a generous bound that catches dask being started for nothing
    assert wall < 10


def test_cli_failure_exit_code_and_one_line(tmp_path):
    path = with_fault_injection(make_pipeline(tmp_path))
    env = dict(os.environ, PYTHONPATH=str(REPO), FPGS_FLOW_FAIL="blocks[block=b002]")
    out = subprocess.run(FPGS + ["run", str(path), "--no-progress"], env=env, capture_output=True, text=True)
    assert out.returncode == 1
    assert "failed blocks[block=b002]: StageError: injected failure" in out.stderr
    assert "Traceback" not in out.stderr
    status = subprocess.run(FPGS + ["status", str(path), "--json"], env=env, capture_output=True, text=True)
    rows = json.loads(status.stdout)
    failed = [r for r in rows if r["state"] == "failed"]
    assert [(r["stage"], r["partition"]) for r in failed] == [("blocks", "block=b002")]


def test_workspace_lock_names_holder(tmp_path):
    path = make_pipeline(tmp_path)
    p = load_pipeline(path)
    with WorkspaceLock(p.workspace):
        with pytest.raises(WorkspaceLocked, match=rf"pid {os.getpid()} on "):
            run_pipeline(p)


def test_clean_removes_stale_artifacts(tmp_path):
    path = make_pipeline(tmp_path)
    run_pipeline(load_pipeline(path))
    make_pipeline(tmp_path, scale=3)
    run_pipeline(load_pipeline(path))
    p = load_pipeline(path)
    n_before = len(list((p.workspace / "artifacts").glob("*/*/*")))
    with WorkspaceLock(p.workspace):
        removed = clean_workspace(p).removed
    assert removed == 6  # old blocks x3, merge, styled x2
    assert len(list((p.workspace / "artifacts").glob("*/*/*"))) == n_before - 6
    assert executed(run_pipeline(load_pipeline(path))) == []


def test_local_cluster_two_workers(tmp_path):
    path = make_pipeline(tmp_path, blocks=4)
    res = run_pipeline(load_pipeline(path), workers=2)
    assert res.ok and len(executed(res)) == 1 + 4 + 1 + 2
    hosts_pids = {
        json.loads(m.read_text())["pid"] for m in (load_pipeline(path).workspace / "artifacts" / "blocks").glob("*/*/_meta.json")
    }
    assert os.getpid() not in hosts_pids  # ran in worker processes


@pytest.mark.slow
def test_remote_cluster_through_scheduler_address(tmp_path):
    from support.dask_cluster import local_dask

    path = make_pipeline(tmp_path, blocks=4)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with local_dask(tmp_path, env, n_workers=2) as cluster:
        out = subprocess.run(FPGS + ["run", str(path), "--scheduler", cluster.address, "--no-progress"],
                             env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert "8 executed" in out.stderr
        pids = {json.loads(m.read_text())["pid"] for m in (tmp_path / "ws" / "artifacts").glob("*/*/*/_meta.json")}
        assert pids <= {pr.pid for pr in cluster.workers}  # every task ran on the cluster's workers


# -- validation --------------------------------------------------------------


def _write(tmp_path: Path, text: str) -> Path:
    shutil.copy(HERE / "engine_stages.py", tmp_path / "engine_stages.py")
    p = tmp_path / "pipeline.yaml"
    p.write_text(textwrap.dedent(text))
    return p


#: (the stages: list of a pipeline with the engine's test plugin, the error it
#: must give): each names the file, the line and the field at fault
REFUSED = {
    "unknown_key": ("""\
          - name: source
            uses: t_source
            params:
              blocks: 2
              colour: red
        """, r"pipeline.yaml:7: stages\[0\]\.params\.colour: unknown key"),
    "wrong_type": ("""\
          - name: source
            uses: t_source
            params: {blocks: many}
        """, r"pipeline.yaml:5: stages\[0\]\.params\.blocks: Input should be a valid integer"),
    "missing_input": ("""\
          - {name: blocks, uses: t_block}
        """, r"stages\[0\]\.inputs: missing required input 'source'"),
    "unknown_reference": ("""\
          - name: blocks
            uses: t_block
            partition: none
            inputs: {source: nowhere}
        """, r"pipeline.yaml:6: stages\[0\]\.inputs\.source: refers to unknown stage 'nowhere'"),
    "cycle": ("""\
          - {name: a, uses: t_block, partition: none, inputs: {source: b}}
          - {name: b, uses: t_block, partition: none, inputs: {source: a}}
        """, r"cycle: a -> b -> a"),
    "unknown_stage_type": ("""\
          - name: a
            uses: t_nothing
        """, r"pipeline.yaml:4: stages\[0\]\.uses: unknown stage type 't_nothing'; known: .*t_source"),
    "unknown_partition": ("""\
          - {name: a, uses: t_source, partition: block}
        """, r"does not support partition 'block'; allowed: none"),
    "unsafe_yaml": ("""\
          - name: source
            uses: !!python/object/apply:os.system ["echo pwned"]
        """, "invalid YAML|could not determine a constructor"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_invalid_pipeline_is_refused_naming_line_and_field(tmp_path, case):
    stages, match = REFUSED[case]
    p = _write(tmp_path, "        plugins: [engine_stages]\n        stages:\n" + stages)
    with pytest.raises(PipelineError, match=match):
        load_pipeline(p)


def test_top_level_typo_and_bad_yaml(tmp_path):
    p = _write(tmp_path, """\
        plugins: [engine_stages]
        stagse: []
        """)
    with pytest.raises(PipelineError, match=r"pipeline.yaml:2: stagse: unknown key"):
        load_pipeline(p)
    p = tmp_path / "bad.yaml"
    p.write_text("stages: [\n  - name: a\n")
    with pytest.raises(PipelineError, match=r"bad.yaml:\d+: invalid YAML"):
        load_pipeline(p)


def test_cli_validation_error_is_one_line(tmp_path):
    p = _write(tmp_path, """\
        plugins: [engine_stages]
        stages:
          - name: source
            uses: t_source
            params: {blocks: many}
        """)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run(FPGS + ["run", str(p)], env=env, capture_output=True, text=True)
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "stages[0].params.blocks" in lines[0]


def _threads_pipeline(tmp_path: Path, marker: str = "") -> Path:
    return _write(tmp_path, f"""\
        workspace: ws
        plugins: [engine_stages]
        stages:
          - name: threads
            uses: t_threads
            params: {{flaky_marker: "{marker}"}}
        """)


def test_torch_threads_are_set_per_worker(tmp_path):
    p = load_pipeline(_threads_pipeline(tmp_path))
    assert run_pipeline(p, workers=2).ok
    got = json.loads(next(p.workspace.glob("artifacts/threads/*/*/threads.json")).read_text())
    share = max(1, (os.cpu_count() or 1) // 2)
    assert got == {"torch": share, "ctx": share}


def test_shared_threads_give_a_lone_task_every_core(tmp_path):
    """``threads_per_task: share``: a task alone on a LocalCluster of 2 takes
    every core (cores // workers without it); in this process it is the default."""
    from fpgs_flow.engine.cluster import busy_local_workers, share_of_cores

    path = _threads_pipeline(tmp_path)
    path.write_text(path.read_text() + "scheduler: {workers: 2, threads_per_task: share}\n")
    p = load_pipeline(path)
    assert run_pipeline(p).ok
    got = json.loads(next(p.workspace.glob("artifacts/threads/*/*/threads.json")).read_text())
    assert got == {"torch": os.cpu_count(), "ctx": os.cpu_count()}
    assert busy_local_workers() == 1  # not on a worker
    assert share_of_cores(2) == max(1, (os.cpu_count() or 1) // 2) and share_of_cores(10**6) == 1
    path.write_text(path.read_text().replace("threads_per_task: share", "threads_per_task: half"))
    with pytest.raises(PipelineError, match="threads_per_task"):
        load_pipeline(path)


def test_retries_cover_a_transient_failure(tmp_path):
    marker = tmp_path / "attempted"
    p = load_pipeline(_threads_pipeline(tmp_path, str(marker)))
    res = run_pipeline(p, retries=0)
    assert res.statuses["threads[_]"] == "failed" and "transient failure" in res.errors["threads[_]"]
    marker.unlink()
    res = run_pipeline(load_pipeline(p.path), retries=1)
    assert res.statuses["threads[_]"] == "executed" and marker.exists()


class _Recorder:
    def __init__(self):
        self.progress: list[tuple[str, float, str]] = []
        self.finished: list[tuple[str, str]] = []

    def stage_expanded(self, stage, tasks):
        pass

    def task_finished(self, task, status, info):
        self.finished.append((task.id, status))

    def task_progress(self, task_id, fraction, message):
        self.progress.append((task_id, fraction, message))

    def stage_skipped(self, stage, reason):
        pass


def test_progress_events_reach_the_client(tmp_path):
    rec = _Recorder()
    p = load_pipeline(make_pipeline(tmp_path, blocks=1, steps=3, sleep=0.05))
    assert run_pipeline(p, workers=1, reporter=rec).ok
    block_events = [e for e in rec.progress if e[0] == "blocks[block=b000]"]
    # events travel worker -> scheduler -> client asynchronously: the last ones
    # may still be in flight when the run ends
    assert block_events, rec.progress
    fractions = [round(f, 2) for _, f, _ in block_events]
    assert fractions == sorted(fractions) and set(fractions) <= {0.33, 0.67, 1.0}
    assert all(m.startswith("step ") for _, _, m in block_events)
    assert ("merge[_]", "executed") in rec.finished


def test_batch_stylize_runs_only_new_styles(tmp_path):
    path = make_pipeline(tmp_path)
    extra = tmp_path / "more_styles"
    for name in ("dusk", "fog"):
        (extra / name / "images").mkdir(parents=True)
        (extra / name / "images" / "ref.png").write_bytes(name.encode() * 3)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    first = subprocess.run(FPGS + ["batch-stylize", str(path), "--styles", str(extra), "--no-progress"],
                           env=env, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    assert "styled[style=dusk]" in first.stdout and "styled[style=fog]" in first.stdout
    (extra / "rain" / "images").mkdir(parents=True)
    (extra / "rain" / "images" / "ref.png").write_bytes(b"rain")
    second = subprocess.run(FPGS + ["batch-stylize", str(path), "--styles", str(extra), "--no-progress"],
                            env=env, capture_output=True, text=True)
    assert second.returncode == 0, second.stderr
    record = latest_record(tmp_path / "ws")
    assert record["mode"] == "batch-stylize"
    assert [k for k, v in record["tasks"].items() if v["status"] == "executed"] == ["styled[style=rain]"]
    dup = subprocess.run(FPGS + ["batch-stylize", str(path), "--styles", str(extra / "dusk" / "images" / "ref.png"),
                                 "--styles", str(extra / "fog" / "images" / "ref.png"), "--no-progress"],
                         env=env, capture_output=True, text=True)
    assert dup.returncode == 2 and "both named 'ref'" in dup.stderr


def test_publish_links_stable_paths_to_artifacts(tmp_path):
    path = make_pipeline(tmp_path)
    path.write_text(path.read_text() + "publish:\n  results/total.json: merge.total.json\n  results/{style}.json: styled.styled.json\n")
    res = run_pipeline(load_pipeline(path))
    assert res.ok
    total = tmp_path / "results" / "total.json"
    assert total.is_symlink() and json.loads(total.read_text())["total"] == 12
    assert json.loads((tmp_path / "results" / "red.json").read_text())["style"] == "red"
    make_pipeline(tmp_path, scale=3)
    path.write_text(path.read_text() + "publish:\n  results/total.json: merge.total.json\n")
    run_pipeline(load_pipeline(path))
    assert json.loads(total.read_text())["total"] == 18  # re-pointed at the new artifact
    bad = path.read_text().replace("merge.total.json", "styled.styled.json")
    path.write_text(bad)
    with pytest.raises(PipelineError, match=r"publish.results/total.json: 'styled' is partitioned by style"):
        load_pipeline(path)


def test_local_cluster_gives_a_task_to_a_free_worker_only():
    """A LocalCluster's scheduler saturates a worker at one task per thread:
    a ready task is not queued behind a long one while another worker is free."""
    from fpgs_flow.engine.cluster import dask_client

    with dask_client(2, None, 1) as client:
        assert client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.WORKER_SATURATION) == 1.0


def test_run_ids_of_one_second_sort_in_start_order():
    # Several runs can start within one second (tests, batch scripts); a
    # listing of runs/ sorted by name must still put them in start order.
    t0 = 1_800_000_000.25
    ids = [new_run_id(t0 + k * 1e-3) for k in range(20)]
    assert sorted(ids) == ids
    assert len(set(new_run_id(t0) for _ in range(50))) == 50
