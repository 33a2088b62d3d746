"""Issue 37: a full disk mid-run, and deleting only what fpgs-flow wrote.

A full disk (ENOSPC, EDQUOT) or a file system turned read-only in the middle
of a run fails the task that hit it (``failed STAGE[PART]: no space left on
device while writing FILE``, exit 1), every independent task still runs, and
the run ends cleanly even when its run record cannot be saved: readers then
count the dead run's tasks as failed, never ``running``. CLI outputs are
written beside their name and renamed, so a full disk leaves no truncated
file or partial folder. ``clean`` deletes only fpgs-flow's artifacts, and a
user folder is never adopted as a workspace. Full disks are real small tmpfs
mounts (we run as root); those tests skip where mount is refused."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.engine import runrecord
from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.lock import WORKSPACE_MARKER, WorkspaceLock, has_workspace_marker
from fpgs_flow.engine.runrecord import UNFINISHED, RunRecord, latest_record
from fpgs_flow.engine.workspace_contents import clean_workspace, pipeline_status
from support.engine_pipelines import executed, make_extended_pipeline, make_pipeline
from support.os_faults import _cli, _fill, _one_error_line, _store

runner = CliRunner()

HOG = '''\
import contextlib
import errno
import os

from fpgs_flow.engine import StageContext, StageParams, stage


class HogParams(StageParams):
    filler: str = ""  # fill the disk through this file first (when FILLER.armed exists), then write
    mb: int = 0  # write this many MB into the artifact
    fault: str = ""  # raise this errno name while writing, as a file system would


@stage("t_hog", version="1", params=HogParams, outputs=["big.bin"])
def t_hog(ctx: StageContext) -> None:
    """Writes more than the disk holds, or fills it for every later task."""
    p = ctx.params
    if p.filler and os.path.exists(p.filler + ".armed"):
        os.unlink(p.filler + ".armed")
        fd = os.open(p.filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        with contextlib.suppress(OSError):
            while True:
                os.write(fd, b"\\0" * 4096)
        os.close(fd)
    if p.fault:
        code = getattr(errno, p.fault)
        raise OSError(code, os.strerror(code))  # f.write's errors name no file
    with open(ctx.output("big.bin"), "wb") as f:
        for _ in range(p.mb * 16):
            f.write(b"\\0" * (64 << 10))
        f.write(b"x")
'''


def _hog_pipeline(folder: Path, **params) -> Path:
    """The tiny engine pipeline plus an independent ``hog`` stage, first."""
    path = make_extended_pipeline(folder, "hog_stages", HOG, "")
    args = ", ".join(f"{k}: {json.dumps(v)}" for k, v in params.items())
    text = path.read_text().replace("stages:\n", f"stages:\n  - name: hog\n    uses: t_hog\n    params: {{{args}}}\n", 1)
    path.write_text(text)
    return path


# ------------------------------------------------------------ a run on a full disk
def test_a_task_that_fills_the_disk_fails_alone_and_the_rest_runs(tmpfs):
    """The hog's write fails (its partial folder is removed, so the space is
    back): that task is failed with the file, every other task runs."""
    folder = tmpfs("full", "2m")
    path = _hog_pipeline(folder, mb=4)
    out = _cli("run", str(path), "--no-progress")
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr and "error:" not in out.stderr, out.stderr
    art = folder / "ws" / "artifacts" / "hog" / "_"
    assert f"failed   hog[_]: no space left on device while writing {art}/" in out.stderr, out.stderr
    assert "7 executed, 0 cached, 1 failed, 0 skipped" in out.stderr, out.stderr
    assert not list(art.glob(".tmp-*"))
    rec = latest_record(folder / "ws")
    assert rec["finished"] is not None and rec["summary"]["failed"] == 1 and rec["summary"]["executed"] == 7


def test_a_disk_full_for_the_rest_of_the_run_fails_every_task_and_ends_cleanly(tmpfs):
    """The hog fills the disk for everyone: each task that runs after it fails
    on its own write and is printed, the run record cannot be saved any more,
    and the run still ends with exit 1 (not a crash naming the workspace).
    Once there is space, `status` shows those tasks failed, not running, and
    `resume` builds everything."""
    folder = tmpfs("full", "2m")
    path = _hog_pipeline(folder, filler=str(folder / "filler"))
    (folder / "filler.armed").write_text("")
    out = _cli("run", str(path), "--no-progress")
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr and "error:" not in out.stderr, out.stderr
    ws = folder / "ws"
    live = [ln for ln in out.stderr.splitlines() if ln.startswith("failed   ")]
    closing = [ln for ln in out.stderr.splitlines() if ln.startswith("  failed ")]
    ids = [ln.split()[1].rstrip(":") for ln in live]
    assert len(ids) == len(set(ids)) >= 2 and "hog[_]" in ids, out.stderr  # each failure printed once, live
    assert [ln.split()[1].rstrip(":") for ln in closing] == ids, out.stderr  # and once in the closing list
    for task, line in zip(ids, live):
        stage = task.split("[", 1)[0]
        assert f": no space left on device while writing {ws / 'artifacts' / stage}/" in line, line
    assert f"{len(ids)} failed" in out.stderr, out.stderr
    assert "record not saved: no space left on device while writing " + str(ws / "runs") in out.stderr, out.stderr
    assert not [p for p in (ws / "runs").iterdir() if ".part" in p.name]  # no temporary left behind
    (folder / "filler").unlink()
    # the record on disk stopped with tasks out; its run is gone, so they are failed
    rows = {(r["stage"], r["partition"]): r for r in json.loads(_cli("status", str(path), "--json").stdout)}
    assert rows[("hog", "_")]["state"] == "failed" and rows[("hog", "_")]["detail"] == UNFINISHED
    assert all(r["state"] != "running" for r in rows.values())
    out = _cli("resume", str(path), "--no-progress")
    assert out.returncode == 0, out.stderr
    rec = latest_record(ws)
    assert rec["finished"] is not None and rec["summary"]["failed"] == 0 and rec["summary"]["executed"] >= len(ids)
    assert {t["status"] for t in rec["tasks"].values()} <= {"executed", "cached"}


@pytest.mark.parametrize("fault, words", [
    ("ENOSPC", "no space left on device while writing"),
    ("EDQUOT", "no space left on device while writing"),
    ("EROFS", "read-only file system:"),
])
def test_a_write_fault_in_a_task_fails_that_task_only(tmp_path, fault, words):
    path = _hog_pipeline(tmp_path, fault=fault)
    res = run_pipeline(load_pipeline(path))
    assert res.statuses["hog[_]"] == "failed"
    art = load_pipeline(path).workspace / "artifacts" / "hog" / "_"
    assert res.errors["hog[_]"].startswith(f"{words} {art}/"), res.errors["hog[_]"]
    assert len(executed(res)) == 7 and res.record_error is None


# ------------------------------------------------------------ the run record
def _failing_saves(monkeypatch, after: int) -> list[int]:
    """Run records can be written ``after`` times, then the disk is full."""
    calls = [0]
    real = runrecord._write_atomic

    def write(path, text):
        calls[0] += 1
        if path.suffix == ".json" and calls[0] > after:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, text)

    monkeypatch.setattr(runrecord, "_write_atomic", write)
    return calls


def test_a_record_that_cannot_be_saved_does_not_stop_the_run(tmp_path, monkeypatch):
    path = make_pipeline(tmp_path)
    _failing_saves(monkeypatch, after=3)  # the start and two tasks submitted
    res = run_pipeline(load_pipeline(path))
    assert res.ok and len(executed(res)) == 7
    assert res.record_error == f"no space left on device while writing {tmp_path / 'ws' / 'runs' / (res.run_id + '.json')}"
    on_disk = json.loads((tmp_path / "ws" / "runs" / f"{res.run_id}.json").read_text())
    assert on_disk["finished"] is None and "running" in {t["status"] for t in on_disk["tasks"].values()}
    # the run is over (its lock released): readers see its tasks failed, not running
    rec = latest_record(tmp_path / "ws")
    assert rec["ended"] == "unfinished" and "running" not in {t["status"] for t in rec["tasks"].values()}
    assert {t["error"] for t in rec["tasks"].values() if t["status"] == "failed"} == {UNFINISHED}
    monkeypatch.undo()
    # its artifacts were committed: nothing runs again, and the next run writes the dead record's end
    assert executed(run_pipeline(load_pipeline(path))) == []
    closed = json.loads((tmp_path / "ws" / "runs" / f"{res.run_id}.json").read_text())
    assert closed["ended"] == "unfinished" and "running" not in {t["status"] for t in closed["tasks"].values()}


def test_a_record_that_cannot_be_saved_at_all(tmp_path, monkeypatch):
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    before = latest_record(tmp_path / "ws")
    _failing_saves(monkeypatch, after=0)
    make_pipeline(tmp_path, scale=5)
    res = run_pipeline(load_pipeline(path))
    assert res.ok and res.record_error and len(executed(res)) == 6
    # the pointer still names the last record that was saved, a finished one
    assert latest_record(tmp_path / "ws")["run_id"] == before["run_id"]
    assert {r.state for r in pipeline_status(load_pipeline(path))} <= {"cached", "done"}  # all built


def test_a_live_run_keeps_its_running_tasks(tmp_path):
    ws = tmp_path / "ws"
    with WorkspaceLock(ws) as lock:
        rec = RunRecord(ws, tmp_path / "pipeline.yaml", "run", token=lock.token)
        rec.set("a[_]", "running", stage="a")
        assert latest_record(ws)["tasks"]["a[_]"]["status"] == "running"  # its holder is alive
    # the lock released without the record's end: the run is gone
    assert latest_record(ws)["tasks"]["a[_]"] == {"stage": "a", "status": "failed", "error": UNFINISHED}


def test_a_killed_run_is_not_running(tmp_path):
    """SIGKILL leaves the lock file naming the run's token; its process is gone."""
    ws = tmp_path / "ws"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with WorkspaceLock(ws) as lock:
        rec = RunRecord(ws, tmp_path / "pipeline.yaml", "run", token=lock.token)
        rec.set("a[_]", "running", stage="a")
    info = {"pid": dead.pid, "host": os.uname().nodename, "command": "fpgs-flow run", "since": "", "token": lock.token}
    (ws / ".lock").write_text(json.dumps(info))
    assert latest_record(ws)["tasks"]["a[_]"]["status"] == "failed"


def test_digest_memo_that_cannot_be_saved_is_not_an_error(tmp_path, monkeypatch):
    from fpgs_flow.engine import hashing

    monkeypatch.setattr(hashing, "RACY_NS", 0)  # a file just written is remembered
    memo = hashing.FingerprintCache(tmp_path / "cache" / "fingerprints.json")
    (tmp_path / "f").write_text("x")
    memo.digest(tmp_path / "f")

    def full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), src, None, dst)

    monkeypatch.setattr(hashing.os, "replace", full)
    memo.save()  # the memo only saves re-hashing: no error
    assert os.listdir(tmp_path / "cache") == []
    monkeypatch.undo()
    memo.save()  # still to be saved, and saved once there is space
    assert json.loads((tmp_path / "cache" / "fingerprints.json").read_text())


# ------------------------------------------------------------ CLI outputs on a full disk
def test_export_onto_a_full_disk_leaves_no_truncated_file(tmp_path, tmpfs):
    store, _ = _store(tmp_path)  # a .ply of about 0.7 MB
    full = tmpfs("full", "1m")
    _fill(full)
    (full / "filler").write_bytes(b"\0" * (700 << 10))  # room for a part of the .ply only
    out = _cli("export", str(store), "--ply", str(full / "x.ply"))
    _one_error_line(out, f"no space left on device while writing {full / 'x.ply'}")
    assert out.returncode == 1
    assert sorted(os.listdir(full)) == ["filler"]  # no x.ply, no hidden temporary
    (full / "filler").unlink()
    out = _cli("export", str(store), "--ply", str(full / "x.ply"))  # no --overwrite needed: nothing was left
    assert out.returncode == 0, out.stderr
    assert (full / "x.ply").stat().st_size == (tmp_path / "in.ply").stat().st_size


def test_a_failed_output_write_keeps_the_old_file(tmp_path):
    from fpgs_flow.cli.outputs import replace_with

    out = tmp_path / "x.ply"
    out.write_text("old")

    def half(p: Path) -> None:
        p.write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(p))

    with pytest.raises(OSError):
        replace_with(out, half)
    assert out.read_text() == "old" and os.listdir(tmp_path) == ["x.ply"]
    with pytest.raises(OSError):
        replace_with(tmp_path / "new.ply", half)
    assert os.listdir(tmp_path) == ["x.ply"]
    (tmp_path / "dir").mkdir()
    (tmp_path / "dir" / "a").write_text("old")

    def folder(p: Path) -> str:
        p.mkdir()
        (p / "b").write_text("new")
        return "done"

    assert replace_with(tmp_path / "dir", folder) == "done"
    assert os.listdir(tmp_path / "dir") == ["b"] and sorted(os.listdir(tmp_path)) == ["dir", "x.ply"]


def test_synth_onto_a_full_disk_says_so_and_leaves_nothing(tmpfs):
    full = tmpfs("full", "512k")  # a tiny city is about 1 MB
    out = _cli("synth", "city", "--out", str(full / "city"), "--size", "tiny")
    line = _one_error_line(out, "no space left on device while writing ", str(full / "city"), after_tasks=True)
    assert out.returncode == 1 and ".tmp-" not in line, line
    assert "libpng" not in out.stderr, out.stderr
    assert os.listdir(full) == []
    r = subprocess.run(["mount", "-o", "remount,size=8m", str(full)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot grow the tmpfs: {r.stderr.strip()}")
    out = _cli("synth", "city", "--out", str(full / "city"), "--size", "tiny")  # a re-run is not refused
    assert out.returncode == 0, out.stderr
    assert (full / "city" / "scene.json").is_file() and os.listdir(full) == ["city"]


# ------------------------------------------------------------ clean deletes only fpgs-flow's artifacts
def _user_tree(ws: Path) -> dict[Path, str]:
    files = {
        ws / "artifacts" / "merge" / "_" / "my_backup" / "total.json": "mine",
        ws / "artifacts" / "mystuff" / "sub" / "deeper" / "notes.txt": "mine",
        ws / "artifacts" / "notes.txt": "mine",
    }
    for f, text in files.items():
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    return files


def test_clean_deletes_only_artifacts_and_reports_the_rest(tmp_path):
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    ws = tmp_path / "ws"
    user = _user_tree(ws)
    # a copy of an artifact under another name, and an artifact the user added a file to
    merge = next((ws / "artifacts" / "merge" / "_").glob("[0-9a-f]*"))
    shutil.copytree(merge, merge.parent / "copy_of_merge")
    block = next((ws / "artifacts" / "blocks" / "block=b000").glob("[0-9a-f]*"))
    (block / "my_plot.png").write_text("mine")
    block_files = sorted(os.listdir(block))
    make_pipeline(tmp_path, scale=3)  # the old blocks, merge and styled are stale
    assert run_pipeline(load_pipeline(path)).ok
    r = runner.invoke(app, ["clean", str(path)])
    assert r.exit_code == 0, r.output
    assert "removed 5 artifact folder(s)" in r.output  # 2 old blocks, merge, 2 styled (the third block is kept)
    kept = [ln.strip() for ln in r.output.splitlines() if ln.strip().startswith("kept ")]
    assert f"kept {block}: holds my_plot.png, which fpgs-flow did not write" in kept, r.output
    assert f"kept {merge.parent / 'copy_of_merge'}: no _meta.json of fpgs-flow's naming it" in kept, r.output
    for f, text in user.items():
        assert f.read_text() == text
    assert (block / "my_plot.png").is_file() and (merge.parent / "copy_of_merge" / "total.json").is_file()
    assert executed(run_pipeline(load_pipeline(path))) == []
    # --all deletes every artifact, and still nothing of the user's
    r = runner.invoke(app, ["clean", str(path), "--all"])
    assert r.exit_code == 0, r.output
    for f, text in user.items():
        assert f.read_text() == text
    left = sorted(str(p.relative_to(ws / "artifacts")) for p in (ws / "artifacts").rglob("*") if p.is_file())
    assert left == sorted([str(f.relative_to(ws / "artifacts")) for f in user]
                          + [f"merge/_/copy_of_merge/{n}" for n in ("_meta.json", "total.json")]
                          + [f"blocks/block=b000/{block.name}/{n}" for n in block_files]), left
    assert not (ws / "artifacts" / "styled").exists()  # emptied folders go


def test_clean_api_reports_what_it_kept(tmp_path):
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    user = _user_tree(tmp_path / "ws")
    p = load_pipeline(path)
    with WorkspaceLock(p.workspace):
        res = clean_workspace(p, everything=True)
    assert res.removed == 7
    assert {str(k.relative_to(p.workspace)) for k, _ in res.kept} == {
        "artifacts/merge/_/my_backup", "artifacts/mystuff/sub/deeper", "artifacts/notes.txt"}
    assert all(f.is_file() for f in user)


# ------------------------------------------------------------ a user folder is not adopted
def test_user_folder_with_artifacts_and_cache_is_not_adopted(tmp_path):
    path = make_pipeline(tmp_path / "proj")
    user = tmp_path / "userproj"
    fig = user / "artifacts" / "thesis" / "ch2" / "figs" / "fig2.txt"
    fig.parent.mkdir(parents=True)
    fig.write_text("figure")
    (user / "cache").mkdir()
    path.write_text(path.read_text().replace("workspace: ws", "workspace: ../userproj"))
    before = sorted(str(q) for q in user.rglob("*"))
    for cmd in (["run", str(path), "--no-progress"], ["clean", str(path), "--all"], ["plan", str(path)]):
        r = runner.invoke(app, cmd)
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert r.exit_code == 2 and len(lines) == 1, r.output
        assert "not an fpgs-flow workspace" in lines[0] and "artifacts/thesis" in lines[0], lines[0]
    assert sorted(str(q) for q in user.rglob("*")) == before  # no marker, no .lock
    assert fig.read_text() == "figure"


def test_an_older_fpgs_flow_workspace_is_adopted(tmp_path):
    """A workspace from before the marker: only fpgs-flow's entries, and its
    artifacts carry their _meta.json. Adopted (and marked) by the next run."""
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    ws = tmp_path / "ws"
    (ws / WORKSPACE_MARKER).unlink()
    assert load_pipeline(path).workspace == ws
    assert executed(run_pipeline(load_pipeline(path))) == [] and has_workspace_marker(ws)
    (ws / WORKSPACE_MARKER).unlink()
    (ws / "artifacts" / "merge" / "_" / "my_backup").mkdir()  # one folder that is not an artifact
    with pytest.raises(PipelineError, match="fpgs-flow did not write artifacts/merge/_/my_backup"):
        load_pipeline(path)
    (ws / "artifacts" / "merge" / "_" / "my_backup").rmdir()
    (ws / "runs" / "notes.txt").write_text("mine")
    with pytest.raises(PipelineError, match="fpgs-flow did not write runs/notes.txt"):
        load_pipeline(path)


# ------------------------------------------------------------ import-ply onto a store holding user files
def test_import_ply_keeps_user_files_in_a_store(tmp_path):
    _, ply = _store(tmp_path, 50)
    out = tmp_path / "scene"
    assert runner.invoke(app, ["import-ply", str(ply), "--out", str(out)]).exit_code == 0
    (out / "notes.txt").write_text("mine")
    r = runner.invoke(app, ["import-ply", str(ply), "--out", str(out)])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and "notes.txt" in lines[0] and "--overwrite" in lines[0], r.output
    assert (out / "notes.txt").read_text() == "mine"
    (out / "notes.txt").unlink()
    (out / "means" / "c" / "keep.me").write_text("mine")  # inside the chunks, but not a chunk
    r = runner.invoke(app, ["import-ply", str(ply), "--out", str(out)])
    assert r.exit_code == 2 and "means/c/keep.me" in r.output, r.output
    (out / "means" / "c" / "keep.me").unlink()
    assert runner.invoke(app, ["import-ply", str(ply), "--out", str(out)]).exit_code == 0  # its own store: replaced
    (out / "notes.txt").write_text("mine")
    assert runner.invoke(app, ["import-ply", str(ply), "--out", str(out), "--overwrite"]).exit_code == 0
    assert not (out / "notes.txt").exists()
