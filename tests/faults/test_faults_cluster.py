"""Faults of the cluster (issue 22): no socket of ours listens beyond the
loopback, a lost scheduler or a cluster without workers ends the run with
one line, and a task of a run that no longer holds the workspace does not
commit (fencing)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from support.engine_pipelines import source_and_blocks

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.lock import WorkspaceLock, holds
from fpgs_flow.engine.stage import StageError
from fpgs_flow.engine.task import TaskSpec, execute_task

HERE = Path(__file__).resolve().parents[1] / "support"
REPO = HERE.parents[1]
FPGS = [sys.executable, "-m", "fpgs_flow.cli"]

PIPELINE = "workspace: ws\nplugins: [engine_stages]\nstages:\n"


def make_pipeline(folder: Path, *, blocks: int = 2, steps: int = 1, sleep: float = 0.0, scheduler: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(HERE / "engine_stages.py", folder / "engine_stages.py")
    path = folder / "pipeline.yaml"
    path.write_text(PIPELINE + source_and_blocks(blocks, f"steps: {steps}, sleep: {sleep}") + scheduler)
    return path


# -- 1. no listening socket beyond the loopback -------------------------------


def _listening() -> set[tuple[int, str, int]]:
    """(pid, ip, port) of every listening inet socket of this process tree."""
    me = psutil.Process()
    out = set()
    for proc in [me, *me.children(recursive=True)]:
        try:
            for c in proc.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN:
                    out.add((proc.pid, c.laddr.ip, c.laddr.port))
        except psutil.Error:  # a child that just exited
            pass
    return out


def _sample_while(fn) -> tuple[object, set[tuple[int, str, int]]]:
    seen: set[tuple[int, str, int]] = set()
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            seen.update(_listening())
            time.sleep(0.05)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        res = fn()
    finally:
        done.set()
        th.join()
    return res, seen


@pytest.mark.parametrize("workers", [0, 2])
def test_no_socket_listens_beyond_loopback(tmp_path, workers):
    before = _listening()
    p = load_pipeline(make_pipeline(tmp_path, blocks=2, steps=3, sleep=0.3))
    res, seen = _sample_while(lambda: run_pipeline(p, workers=workers))
    assert res.ok
    ours = seen - before
    assert ours, "the sampler saw no listening socket: the run did not start dask while sampled"
    wide = sorted(s for s in ours if s[1] not in ("127.0.0.1", "::1"))
    assert not wide, f"listening beyond the loopback: {wide}"


# -- 2. a lost scheduler, a cluster without workers ----------------------------


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO))


def _start_cluster(tmp_path: Path) -> tuple[str, subprocess.Popen, subprocess.Popen]:
    from support.dask_cluster import start_local_dask

    cluster = start_local_dask(tmp_path, _env(), n_workers=1)
    try:
        # the flags docs/engine.md recommends keep an external cluster on the loopback
        for pr in cluster.processes:
            ips = {c.laddr.ip for c in psutil.Process(pr.pid).net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
            assert ips == {"127.0.0.1"}, ips
    except BaseException:
        cluster.stop()
        raise
    return cluster.address, cluster.scheduler, cluster.workers[0]


def _stop(*procs: subprocess.Popen) -> None:
    for pr in procs:
        if pr.poll() is None:
            pr.kill()
        pr.wait(timeout=10)


def _run_and_kill(tmp_path: Path, path: Path, address: str, victim: subprocess.Popen) -> tuple[subprocess.CompletedProcess, float]:
    """Run the CLI against ``address``; SIGKILL ``victim`` once a block task
    is under way. Returns the CLI's outcome and seconds from kill to exit."""
    cli = subprocess.Popen(FPGS + ["run", str(path), "--scheduler", address, "--no-progress"], env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not list((tmp_path / "ws" / "artifacts" / "blocks").glob("*/.tmp-*/step0.txt")):
            assert cli.poll() is None, cli.communicate()
            assert time.time() < deadline, "no block task started"
            time.sleep(0.05)
        victim.send_signal(signal.SIGKILL)
        killed = time.time()
        out, err = cli.communicate(timeout=60)
        return subprocess.CompletedProcess(cli.args, cli.returncode, out, err), time.time() - killed
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.wait()


def _run_losing(tmp_path: Path, path: Path, lost: str) -> tuple[subprocess.CompletedProcess, float, str]:
    """Run ``path`` on a fresh scheduler and worker and SIGKILL the ``lost``
    one (``"scheduler"`` or ``"worker"``) mid-run; the run must fail (exit 1).
    Returns the CLI's outcome, seconds from kill to exit, and the address."""
    address, sched, worker = _start_cluster(tmp_path)
    try:
        out, after_kill = _run_and_kill(tmp_path, path, address, sched if lost == "scheduler" else worker)
    finally:
        _stop(sched, worker)
    assert out.returncode == 1, out.stderr
    return out, after_kill, address


def _record(tmp_path: Path) -> dict:
    runs = tmp_path / "ws" / "runs"
    return json.loads((runs / f"{(runs / 'latest').read_text().strip()}.json").read_text())


def _settled_lines(stderr: str) -> dict[str, list[str]]:
    """task id -> the lines that reported it failed or skipped (the live
    per-task lines and the closing ``  failed ID: ...`` list)."""
    import re

    out: dict[str, list[str]] = {}
    for ln in stderr.splitlines():
        m = re.match(r"^\s*(failed|skipped)\s+(\S+?):? ", ln)
        if m:
            out.setdefault(m.group(2).rstrip(":"), []).append(m.group(1))
    return out


def test_lost_scheduler_ends_the_run_with_one_line(tmp_path):
    path = make_pipeline(tmp_path, blocks=2, steps=40, sleep=0.25)
    with open(path, "a") as f:  # a task below the blocks: out on the cluster too when it is lost
        f.write("  - name: merge\n    uses: t_merge\n    inputs: {blocks: blocks}\n")
    out, after_kill, address = _run_losing(tmp_path, path, "scheduler")
    assert after_kill < 30, f"took {after_kill:.1f} s after the scheduler died"
    lines = [ln for ln in out.stderr.splitlines() if "dask scheduler" in ln]
    assert lines == [f"  stopped: the dask scheduler at {address} was lost"], out.stderr
    assert "NoneType" not in out.stderr and "Traceback" not in out.stderr, out.stderr
    rec = _record(tmp_path)
    assert rec["finished"] is not None and rec["aborted"] == lines[0].split("stopped: ")[1]
    statuses = {k: v["status"] for k, v in rec["tasks"].items()}
    assert statuses["source[_]"] == "executed"  # committed before the loss, and kept
    assert list((tmp_path / "ws" / "artifacts" / "source").glob("*/*/_meta.json"))
    block_states = {v for k, v in statuses.items() if k.startswith("blocks[")}
    assert "failed" in block_states and block_states <= {"failed", "skipped"}
    assert all(v["error"] in (rec["aborted"], "an upstream task failed")
               for k, v in rec["tasks"].items() if k.startswith("blocks["))
    # each unfinished task is reported once, as the summary counts it (a block
    # that was out failed; the merge below it skipped, not also failed)
    assert statuses["merge[_]"] == "skipped" and rec["tasks"]["merge[_]"]["error"] == "an upstream task failed"
    reported = _settled_lines(out.stderr)
    bad = {k: v for k, v in statuses.items() if v in ("failed", "skipped")}
    assert {k: len(v) for k, v in reported.items()} == {k: 1 for k in bad}, out.stderr
    assert {k: v[0] for k, v in reported.items()} == bad, out.stderr
    n_failed = sum(v == "failed" for v in bad.values())
    assert f"{n_failed} failed, {len(bad) - n_failed} skipped" in out.stderr, out.stderr


def test_no_live_workers_ends_the_run(tmp_path):
    path = make_pipeline(tmp_path, blocks=2, steps=40, sleep=0.25, scheduler="scheduler: {no_workers_timeout: 2}\n")
    out, after_kill, address = _run_losing(tmp_path, path, "worker")
    assert after_kill < 20, f"took {after_kill:.1f} s after the last worker died"
    lines = [ln for ln in out.stderr.splitlines() if "dask worker" in ln]
    assert lines == [f"  stopped: no live dask workers at {address} for 2 s"], out.stderr
    assert "Traceback" not in out.stderr
    assert _record(tmp_path)["tasks"]["source[_]"]["status"] == "executed"


def test_no_workers_timeout_must_be_positive(tmp_path):
    from fpgs_flow.engine.config import PipelineError

    path = make_pipeline(tmp_path, scheduler="scheduler: {no_workers_timeout: 0}\n")
    with pytest.raises(PipelineError, match="no_workers_timeout"):
        load_pipeline(path)


# -- 3. fencing: only the holder of the workspace commits ---------------------


def _spec(tmp_path: Path, fence: str | None) -> TaskSpec:
    """A t_source task spec, as the engine would hand it to a worker."""
    shutil.copy(HERE / "engine_stages.py", tmp_path / "engine_stages.py")
    ws = tmp_path / "ws"
    key = "ab" * 32
    return TaskSpec(
        task_id="source", stage="source", stage_type="t_source", plugins=["engine_stages"], base=str(tmp_path),
        params={"blocks": 2, "base": 1}, partition={}, inputs={}, key=key, identity={},
        artifact_dir=str(ws / "artifacts" / "source" / "_" / key), outputs=["values.json"], dataset=None,
        fence=fence,
    )


def test_stale_token_does_not_commit(tmp_path):
    with WorkspaceLock(tmp_path / "ws") as lock:
        spec = _spec(tmp_path, fence="0" * 32)
        assert not holds(tmp_path / "ws", spec.fence) and holds(tmp_path / "ws", lock.token)
        with pytest.raises(StageError, match=rf"run 0{{32}} no longer holds the workspace .*ws; result discarded"):
            execute_task(spec)
    part = tmp_path / "ws" / "artifacts" / "source" / "_"
    assert list(part.iterdir()) == []  # neither the artifact nor its .tmp folder


def test_released_lock_does_not_commit(tmp_path):
    """An orphan of a run that exited normally finds an empty lock file."""
    with WorkspaceLock(tmp_path / "ws") as lock:
        token = lock.token
    assert (tmp_path / "ws" / ".lock").read_text() == ""
    with pytest.raises(StageError, match="no longer holds the workspace"):
        execute_task(_spec(tmp_path, fence=token))
    assert not Path(_spec(tmp_path, fence=token).artifact_dir).exists()


def test_holder_commits(tmp_path):
    with WorkspaceLock(tmp_path / "ws") as lock:
        spec = _spec(tmp_path, fence=lock.token)
        res = execute_task(spec)
    assert res["status"] == "executed"
    assert (Path(spec.artifact_dir) / "values.json").exists()
    assert json.loads((Path(spec.artifact_dir) / "_meta.json").read_text())["key"] == spec.key


def test_run_passes_its_token_to_tasks(tmp_path, monkeypatch):
    """A run whose lock file is taken over mid-run (a later run's token)
    commits nothing more; its tasks fail with the fencing message."""
    import fpgs_flow.engine.lock as lockmod

    real_enter = lockmod.WorkspaceLock.__enter__

    def enter_then_lose(self):
        real_enter(self)
        self.path.write_text(json.dumps({"pid": 1, "host": "elsewhere", "command": "x", "since": "", "token": "later"}))
        return self

    monkeypatch.setattr(lockmod.WorkspaceLock, "__enter__", enter_then_lose)
    res = run_pipeline(load_pipeline(make_pipeline(tmp_path, blocks=2)))
    assert res.statuses["source[_]"] == "failed"
    assert "no longer holds the workspace" in res.errors["source[_]"]
    assert not list((tmp_path / "ws" / "artifacts").glob("*/*/*/_meta.json"))
