"""Issue 22, cache faults: a digest memo fooled by a restored mtime, corrupt
artifacts that nothing noticed, and plan/status writing into the workspace."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.engine import hashing
from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.hashing import FingerprintCache, file_sha256, tree_digest
from fpgs_flow.engine.verify import artifact_problem, verify_pipeline
from support.engine_pipelines import executed, make_extended_pipeline, make_pipeline

# a stage below the per-style one, so that "everything below it" is visible
AFTER_PLUGIN = '''
import json
from fpgs_flow.engine import StageContext, stage


@stage("t_after_style", version="1", inputs=["styled"], outputs=["after.json"], partitioning=("style",))
def t_after_style(ctx: StageContext) -> None:
    styled = json.loads((ctx.inputs["styled"] / "styled.json").read_text())
    ctx.output("after.json").write_text(json.dumps({"after": styled["v"]}))
'''

AFTER_STAGE = """  - name: after
    uses: t_after_style
    inputs: {styled: styled}
"""


def make_long_pipeline(folder: Path) -> Path:
    return make_extended_pipeline(folder, "faults_cache_stages", AFTER_PLUGIN, AFTER_STAGE)


def same_size_edit(path: Path, new: bytes) -> None:
    """Rewrite a file in place with other bytes of the same length and put
    its atime/mtime back to the nanosecond (what `touch -r` does)."""
    st = path.stat()
    assert len(new) == st.st_size and new != path.read_bytes()
    with open(path, "r+b") as f:
        f.write(new)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_mtime_ns == st.st_mtime_ns and path.stat().st_size == st.st_size


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


# -- 1. the digest memo -------------------------------------------------------


def test_same_size_edit_with_restored_mtime_reruns_the_task_and_below(tmp_path, monkeypatch):
    monkeypatch.setattr(hashing, "RACY_NS", 0)  # remember even files written a moment ago
    path = make_long_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    red = tmp_path / "styles" / "red.png"
    memo = json.loads((tmp_path / "ws" / "cache" / "fingerprints.json").read_text())
    assert str(red.resolve()) in memo  # the memo is really consulted below

    same_size_edit(red, b"RED-IMAGE")
    plan = run_pipeline(load_pipeline(path), dry_run=True)
    assert plan.statuses["styled[style=red]"] == "would run"
    assert plan.reasons["styled[style=red]"].startswith("input changed (red.png")
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == ["after[style=red]", "styled[style=red]"]

    # the keys are the ones a fresh digest gives: without the memo, all cached
    (tmp_path / "ws" / "cache" / "fingerprints.json").unlink()
    assert run_pipeline(load_pipeline(path), dry_run=True).counts == {"cached": 9}


def test_old_three_element_memo_entries_are_rehashed(tmp_path, monkeypatch):
    monkeypatch.setattr(hashing, "RACY_NS", 0)
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    memo_file = tmp_path / "ws" / "cache" / "fingerprints.json"
    # the former format, [size, mtime, digest], with size and mtime matching but a wrong digest
    old = {}
    for f in (tmp_path / "styles").iterdir():
        st = f.resolve().stat()
        old[str(f.resolve())] = [st.st_size, st.st_mtime_ns, "0" * 64]
    memo_file.write_text(json.dumps(old))
    res = run_pipeline(load_pipeline(path))
    assert executed(res) == []  # re-hashed: same keys, nothing re-runs
    for bad in ("[]", "{not json", json.dumps({str((tmp_path / "styles" / "red.png").resolve()): 7})):
        memo_file.write_text(bad)
        assert executed(run_pipeline(load_pipeline(path))) == []


def test_memo_keys_on_inode_and_ctime_and_skips_racy_files(tmp_path, monkeypatch):
    f = tmp_path / "a.bin"
    f.write_bytes(b"aaaa")
    cache = FingerprintCache(tmp_path / "fp.json")
    assert cache.digest(f) == file_sha256(f)
    assert str(f.resolve()) not in cache._data  # written just now: not remembered
    monkeypatch.setattr(hashing, "RACY_NS", 0)
    cache.digest(f)
    size, mtime, ino, ctime, _ = cache._data[str(f.resolve())]
    assert (size, mtime, ino) == (4, f.stat().st_mtime_ns, f.stat().st_ino)
    # replaced by a rename with the same size and mtime: another inode
    g = tmp_path / "b.bin"
    g.write_bytes(b"bbbb")
    os.utime(g, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns))
    os.replace(g, f)
    assert cache.digest(f) == file_sha256(f) == hashing.hashlib.sha256(b"bbbb").hexdigest()


def test_image_checker_notices_a_same_size_edit(tmp_path):
    cv2 = pytest.importorskip("cv2")
    import numpy as np

    from fpgs_flow.data.common import ImageChecker

    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), np.full((6, 8, 3), 128, np.uint8))
    cache_file = tmp_path / "ingest_cache.json"
    first = ImageChecker(cache_file)
    assert first.size(img, "list.txt") == (8, 6)
    first.save()
    again = ImageChecker(cache_file)
    assert again.size(img, "list.txt") == (8, 6) and again.reused == 1
    same_size_edit(img, b"\0" * img.stat().st_size)
    with pytest.raises(ValueError, match="frame.png: image is unreadable"):
        ImageChecker(cache_file).size(img, "list.txt")
    # an entry of the former shape [size, mtime, w, h] is decoded again, not trusted
    cv2.imwrite(str(img), np.full((6, 8, 3), 128, np.uint8))
    st = img.stat()
    cache_file.write_text(json.dumps({str(img.resolve()): [st.st_size, st.st_mtime_ns, 99, 99]}))
    old = ImageChecker(cache_file)
    assert old.size(img, "list.txt") == (8, 6) and old.decoded == 1


# -- 2. corrupt artifacts: verify, and resume rebuilds them --------------------


def test_verify_names_the_corrupt_file_and_resume_rebuilds_only_it(tmp_path):
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    r = cli("verify", str(path))
    assert r.exit_code == 0, r.output
    assert "7 artifact(s) checked, 0 corrupt" in r.output

    art = next((tmp_path / "ws" / "artifacts" / "blocks" / "block=b001").iterdir())
    victim = art / "result.json"
    original = victim.read_bytes()
    victim.write_bytes(b"#" * len(original))  # garbage of the same size
    r = cli("verify", str(path))
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.startswith("corrupt ")]
    assert lines == [f"corrupt blocks[block=b001]: {art}: result.json differs"]
    assert "1 corrupt" in r.output

    res = run_pipeline(load_pipeline(path), mode="resume")
    assert executed(res) == ["blocks[block=b001]"]
    assert res.reasons["blocks[block=b001]"] == "failed verification: result.json differs"
    assert victim.read_bytes() == original  # same key, same folder, original bytes
    assert not [p for p in art.parent.iterdir() if p.name.startswith(".")]
    r = cli("verify", str(path))
    assert r.exit_code == 0, r.output
    assert executed(run_pipeline(load_pipeline(path))) == []


def test_verify_reports_missing_and_extra_files_and_old_artifacts(tmp_path):
    path = make_pipeline(tmp_path, steps=2)
    assert run_pipeline(load_pipeline(path)).ok
    art = next((tmp_path / "ws" / "artifacts" / "blocks" / "block=b000").iterdir())
    meta = json.loads((art / "_meta.json").read_text())
    assert set(meta["outputs_files"]) == {"result.json", "step0.txt", "step1.txt"}
    assert meta["outputs_digest"] == tree_digest(art, exclude=["_meta.json"])

    (art / "step1.txt").unlink()
    assert artifact_problem(art, meta) == "missing step1.txt"
    (art / "step1.txt").write_text("1")
    (art / "notes.txt").write_text("left here by hand")
    assert artifact_problem(art, meta) == "extra notes.txt"
    (art / "notes.txt").unlink()
    assert artifact_problem(art, meta) is None

    # an artifact written before per-file digests: its tree digest still tells
    del meta["outputs_files"]
    assert artifact_problem(art, meta) is None
    (art / "step0.txt").write_text("X")
    assert "differ from the recorded digest" in artifact_problem(art, meta)

    # the metadata file itself is gone: the artifact is not built, not corrupt
    (next((tmp_path / "ws" / "artifacts" / "merge" / "_").iterdir()) / "_meta.json").unlink()
    report = verify_pipeline(load_pipeline(path))
    assert [c.task_id for c in report.corrupt] == ["blocks[block=b000]"]
    assert (report.not_built, report.checked) == (1, 6)  # merge; the styles below keep their keys


# -- 3. plan, status and verify write nothing ---------------------------------


def _snapshot(root: Path) -> dict[str, int]:
    out = {str(root): root.stat().st_mtime_ns}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            out[str(p)] = p.lstat().st_mtime_ns
    return out


@contextlib.contextmanager
def immutable(*folders: Path):
    done: list[Path] = []
    try:
        for f in folders:
            r = subprocess.run(["chattr", "+i", str(f)], capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"chattr +i does not work here: {r.stderr.strip()}")
            done.append(f)
        yield
    finally:
        for f in reversed(done):
            subprocess.run(["chattr", "-i", str(f)], check=False)


def test_plan_status_verify_write_nothing_into_the_workspace(tmp_path, monkeypatch):
    monkeypatch.setattr(hashing, "RACY_NS", 0)  # a writing planner would save its memo
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    ws = tmp_path / "ws"
    # a stale memo makes the planner hash again: a writing planner would save it
    (ws / "cache" / "fingerprints.json").unlink()
    (tmp_path / "styles" / "red.png").write_bytes(b"another red image")
    before = _snapshot(ws)
    for cmd in (["plan", str(path)], ["status", str(path)], ["verify", str(path)], ["run", "--dry-run", str(path)]):
        r = cli(*cmd)
        assert r.exit_code == 0, (cmd, r.output)
    assert _snapshot(ws) == before

    with immutable(ws, ws / "cache"):
        r = cli("plan", str(path))
        assert r.exit_code == 0, r.output
        assert "plan: 1 task(s) would run" in r.output
        r = cli("status", str(path), "--json")
        assert r.exit_code == 0, r.output
        assert {row["state"] for row in json.loads(r.stdout)} >= {"done", "missing"}
        assert cli("verify", str(path)).exit_code == 0
    assert _snapshot(ws) == before


def test_planner_read_only_never_calls_a_write(tmp_path, monkeypatch):
    monkeypatch.setattr(hashing, "RACY_NS", 0)  # a writing planner would save its memo
    path = make_pipeline(tmp_path)
    assert run_pipeline(load_pipeline(path)).ok
    (tmp_path / "ws" / "cache" / "fingerprints.json").unlink()

    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(os, "replace", refuse)
    monkeypatch.setattr(Path, "write_text", refuse)
    monkeypatch.setattr(Path, "mkdir", refuse)
    assert run_pipeline(load_pipeline(path), dry_run=True).counts == {"cached": 7}
    from fpgs_flow.engine.workspace_contents import pipeline_status

    assert {r.state for r in pipeline_status(load_pipeline(path))} == {"done"}
    assert verify_pipeline(load_pipeline(path)).ok


SYNTH_PIPELINE = """\
workspace: ws
dataset: city.yaml
stages:
  - name: ingest
    uses: ingest
"""


def test_plan_and_status_do_not_generate_a_missing_synthetic_dataset(tmp_path):
    (tmp_path / "city.yaml").write_text("name: c\nreader: colmap\nroot: ds\nsequences: ['0']\nsynthetic: {kind: city, size: tiny, seed: 0}\n")
    path = tmp_path / "pipeline.yaml"
    path.write_text(SYNTH_PIPELINE)
    for cmd in ("plan", "status", "verify"):
        r = cli(cmd, str(path))
        assert r.exit_code == 2, r.output
        msg = r.output.strip()
        assert "\n" not in msg and "Traceback" not in msg
        assert "pipeline.yaml:2: dataset:" in msg and "is not generated yet" in msg and "`fpgs-flow run` generates it" in msg
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ws").exists()
    from fpgs_flow.engine.prepare import load_prepared

    p = load_prepared(path)  # what run / resume / batch-stylize do: the synth stage makes the dataset first
    assert (tmp_path / "ds" / "sparse").is_dir() and p.dataset["root"] == str(tmp_path / "ds")  # the name it is known by
    assert (tmp_path / "ds").is_symlink()  # published from the synth stage's artifact: committed whole
