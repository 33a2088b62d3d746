"""The kill -9 matrix of the fault suite: SIGKILL of the client at several
points of a run, of the worker processes of a LocalCluster, and of one
worker of a real ``dask scheduler`` cluster. Whatever was killed, running
again (``resume``) ends with artifacts identical to an uninterrupted run,
no temporary folders left, and only the missing tasks executed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import pytest

from support.engine_pipelines import artifact_digests

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]
ROOT = Path(__file__).resolve().parents[2]

# Every stage sleeps, so that each kill point below lies inside the run.
PLUGIN = '''\
import json, time
from fpgs_flow.engine import StageContext, StageParams, stage


class P(StageParams):
    sleep: float = 0.3


@stage("k_source", version="1", params=P, outputs=["values.json"], publishes=["block"])
def k_source(ctx: StageContext) -> None:
    time.sleep(ctx.params.sleep)
    ctx.output("values.json").write_text(json.dumps({f"b{i}": i + 1 for i in range(3)}))
    ctx.publish_partitions("block", [f"b{i}" for i in range(3)])


@stage("k_block", version="1", params=P, inputs=["source"], outputs=["result.json"], partitioning=("block",))
def k_block(ctx: StageContext) -> None:
    values = json.loads((ctx.inputs["source"] / "values.json").read_text())
    for step in range(3):
        (ctx.out_dir / f"step{step}.txt").write_text(str(step))
        time.sleep(ctx.params.sleep)
    ctx.output("result.json").write_text(json.dumps(values[ctx.partition["block"]] * 10))


@stage("k_merge", version="1", params=P, inputs=["blocks"], outputs=["total.json"])
def k_merge(ctx: StageContext) -> None:
    total = sum(json.loads((p / "result.json").read_text()) for p in ctx.inputs["blocks"].values())
    time.sleep(ctx.params.sleep)
    ctx.output("total.json").write_text(json.dumps(total))


@stage("k_final", version="1", params=P, inputs=["total"], outputs=["final.json"])
def k_final(ctx: StageContext) -> None:
    time.sleep(ctx.params.sleep)
    total = json.loads((ctx.inputs["total"] / "total.json").read_text())
    ctx.output("final.json").write_text(json.dumps({"final": total + 1}))
'''

PIPELINE = """\
workspace: ws
plugins: [kill_stages]
scheduler: {{workers: {workers}}}
stages:
  - {{name: source, uses: k_source}}
  - {{name: blocks, uses: k_block, inputs: {{source: source}}}}
  - {{name: merge, uses: k_merge, inputs: {{blocks: blocks}}}}
  - {{name: final, uses: k_final, inputs: {{total: merge}}}}
"""
N_TASKS = 1 + 3 + 1 + 1


def _project(folder: Path, workers: int = 0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "kill_stages.py").write_text(PLUGIN)
    path = folder / "pipeline.yaml"
    path.write_text(textwrap.dedent(PIPELINE.format(workers=workers)))
    return path


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT))


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(FPGS + list(args) + ["--no-progress"], env=_env(), capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def expected(tmp_path_factory) -> dict[str, tuple[str, str]]:
    """The artifacts of an uninterrupted run (keys do not depend on where the project lies)."""
    folder = tmp_path_factory.mktemp("clean")
    out = _cli("run", str(_project(folder)))
    assert out.returncode == 0, out.stderr
    return artifact_digests(folder / "ws")


def _committed(ws: Path, stage: str = "*") -> int:
    """Committed artifacts: a ``_meta.json`` in a final folder. A task writes its
    ``_meta.json`` inside its ``.tmp-*`` folder just before the rename (and
    pathlib's ``*`` matches dot names), so those are not counted."""
    return sum(1 for m in ws.glob(f"artifacts/{stage}/*/*/_meta.json") if not m.parent.name.startswith("."))


def _wait(cond: Callable[[], bool], proc: subprocess.Popen, what: str, timeout: float = 60) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended before {what}")
        time.sleep(0.01)
    proc.kill()
    pytest.fail(f"the run never reached {what}")


def _resume_and_check(path: Path, ws: Path, expected: dict, committed_before: int) -> None:
    out = _cli("resume", str(path))
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    # only what the killed run had not committed is executed again
    assert f"{N_TASKS - committed_before} executed, {committed_before} cached" in out.stderr
    assert artifact_digests(ws) == expected
    assert not list(ws.glob("artifacts/*/*/.tmp-*"))
    again = _cli("run", str(path))
    assert f"0 executed, {N_TASKS} cached" in again.stderr


# kill points of the client: (description, condition on the workspace)
CLIENT_POINTS = {
    "in the first task": lambda ws: bool(list(ws.glob("artifacts/source/*/.tmp-*"))),
    "right after the first commit": lambda ws: _committed(ws) >= 1,
    "inside a block task, after its first partial file": lambda ws: bool(list(ws.glob("artifacts/blocks/*/.tmp-*/step0.txt"))),
    "inside a block task, after its last partial file": lambda ws: bool(list(ws.glob("artifacts/blocks/*/.tmp-*/step2.txt"))),
    "after two blocks were committed": lambda ws: _committed(ws, "blocks") >= 2,
    "in the merge": lambda ws: bool(list(ws.glob("artifacts/merge/*/.tmp-*"))),
    "in the last task": lambda ws: bool(list(ws.glob("artifacts/final/*/.tmp-*"))),
}


@pytest.mark.parametrize("point", list(CLIENT_POINTS))
def test_sigkill_of_the_client_then_resume(tmp_path, expected, point):
    path = _project(tmp_path)
    ws = tmp_path / "ws"
    proc = subprocess.Popen(FPGS + ["run", str(path), "--no-progress"], env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    _wait(lambda: CLIENT_POINTS[point](ws), proc, point)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    committed = _committed(ws)
    assert committed < N_TASKS  # it really was interrupted
    _resume_and_check(path, ws, expected, committed)


def _dask_worker_processes(root: psutil.Process) -> list[psutil.Process]:
    """The worker processes a LocalCluster spawned (its nannies live in the client)."""
    out = []
    for child in root.children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in cmd:
            out.append(child)
    return out


def test_sigkill_of_local_cluster_workers_then_resume(tmp_path, expected):
    path = _project(tmp_path, workers=2)
    ws = tmp_path / "ws"
    proc = subprocess.Popen(FPGS + ["run", str(path), "--no-progress"], env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait(lambda: bool(list(ws.glob("artifacts/blocks/*/.tmp-*/step0.txt"))), proc, "a block task")
        victims = _dask_worker_processes(psutil.Process(proc.pid))
        assert victims, "no worker process found"
        for v in victims:
            v.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "Traceback" not in err
    # dask's nannies restart the workers and re-run their tasks; should the
    # run still fail a task, resume completes it
    if proc.returncode != 0:
        assert proc.returncode == 1, err
        out = _cli("resume", str(path))
        assert out.returncode == 0, out.stderr
    assert artifact_digests(ws) == expected
    assert not list(ws.glob("artifacts/*/*/.tmp-*"))


@pytest.mark.slow
def test_sigkill_of_one_worker_of_a_dask_cluster(tmp_path, expected):
    from support.dask_cluster import local_dask

    path = _project(tmp_path)
    ws = tmp_path / "ws"
    env = dict(_env(), PYTHONPATH=f"{ROOT}{os.pathsep}{tmp_path}")  # the workers import the plugin too
    with local_dask(tmp_path, env, n_workers=2) as cluster:
        run = subprocess.Popen(FPGS + ["run", str(path), "--scheduler", cluster.address, "--no-progress"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _wait(lambda: bool(list(ws.glob("artifacts/blocks/*/.tmp-*/step0.txt"))), run, "a block task")
        cluster.workers[0].send_signal(signal.SIGKILL)
        _, err = run.communicate(timeout=120)
        assert "Traceback" not in err
        if run.returncode != 0:  # the surviving worker can finish the work on resume
            assert run.returncode == 1, err
            out = subprocess.run(FPGS + ["resume", str(path), "--scheduler", cluster.address, "--no-progress"],
                                 env=env, capture_output=True, text=True, timeout=120)
            assert out.returncode == 0, out.stderr
    assert artifact_digests(ws) == expected
    assert not list(ws.glob("artifacts/*/*/.tmp-*"))
