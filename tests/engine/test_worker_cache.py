"""A worker's cache with a size budget (FPGS_FLOW_CACHE_MAX_BYTES): least
recently used entries are evicted after each task, hard links are counted
once, an entry in use by any process is kept, and a task whose input was
evicted fetches it again with the same bytes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from support.engine_pipelines import REPO, artifact_digests, executed, make_pipeline
from support.s3_server import s3_server

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.worker_cache import BUDGET_ENV, Leases, cache_budget, entries, parse_size, trim, usage
from fpgs_flow.errors import UserInputError


def fake_cache(root: Path) -> dict[str, Path]:
    """One entry of each kind, used in a known order, plus scratch and a
    file that is not the cache's (weights)."""
    part = root / "workspaces/abc/artifacts/st/_"
    made = {"k_old": part / "k_old", "k_new": part / "k_new", "blob_a": root / "inputs/aaaa",
            "blob_b": root / "inputs/bbbb", "tree": root / "trees/t1", "mirror": root / "datasets/d1"}
    for name in ("k_old", "k_new"):
        made[name].mkdir(parents=True)
        (made[name] / "result.json").write_bytes(b"x" * 1000)
    made["blob_a"].parent.mkdir(parents=True)
    made["blob_a"].write_bytes(b"a" * 500)
    made["blob_b"].write_bytes(b"b" * 300)
    made["tree"].mkdir(parents=True)
    os.link(made["blob_a"], made["tree"] / "a.png")  # as a shipped folder is laid out
    (made["tree"] / ".complete").write_text("")
    made["mirror"].mkdir(parents=True)
    (made["mirror"] / "f.bin").write_bytes(b"d" * 400)
    (part / ".tmp-123-abc").mkdir()
    (part / ".tmp-123-abc/big").write_bytes(b"s" * 2000)  # a running task's scratch
    (root / "inputs/.cccc.get-1").write_bytes(b"p" * 100)  # a partial download
    (root / "weights").mkdir()
    (root / "weights/w.pt").write_bytes(b"w" * 5000)
    for t, name in enumerate(("k_old", "blob_b", "mirror", "blob_a", "tree", "k_new")):
        os.utime(made[name], (100 + t, 100 + t))
    return made


def test_the_least_recently_used_entries_go_first_and_a_hard_link_counts_once(tmp_path):
    made = fake_cache(tmp_path)
    assert sorted(entries(tmp_path)) == sorted(made.values())
    # the blob and its link in the tree are one file; weights are not the cache's
    assert usage(tmp_path).total == 1000 + 1000 + 500 + 300 + 400 + 2000 + 100
    out = trim(tmp_path, 5300 - 1001)
    assert out == {"evicted_bytes": 1300, "evicted_entries": 2, "cache_bytes": 4000}
    assert not made["k_old"].exists() and not made["blob_b"].exists()
    assert all(made[n].exists() for n in ("mirror", "blob_a", "tree", "k_new"))
    # down to the scratch: every entry goes, the blob with the tree that links it; scratch and weights stay
    out = trim(tmp_path, 2100)
    assert out == {"evicted_bytes": 500 + 400 + 1000, "evicted_entries": 4, "cache_bytes": 2100}
    assert entries(tmp_path) == [] and (tmp_path / "weights/w.pt").stat().st_size == 5000
    assert (tmp_path / "workspaces/abc/artifacts/st/_/.tmp-123-abc/big").is_file()
    assert (tmp_path / "inputs/.cccc.get-1").is_file()
    assert not [p for p in tmp_path.rglob(".evict-*")]
    # what is left is over a budget of 0: said so, nothing more to take
    assert trim(tmp_path, 0) == {"evicted_bytes": 0, "evicted_entries": 0, "cache_bytes": 2100, "cache_over_budget": True}


def test_a_blob_laid_out_in_a_tree_in_use_is_as_recent_as_the_tree(tmp_path):
    made = fake_cache(tmp_path)
    os.utime(made["tree"], (1e10, 1e10))  # the tree used last; its blob was fetched long before
    trim(tmp_path, 5300 - 1000 - 300 - 400 - 1000)
    assert made["blob_a"].exists() and made["tree"].exists() and not made["k_new"].exists()


def test_an_entry_held_by_a_task_of_this_process_stays_and_use_marks_it_recent(tmp_path):
    made = fake_cache(tmp_path)
    leases = Leases()
    assert leases.hold(made["k_old"])  # the oldest: would go first
    assert made["k_old"].stat().st_mtime > made["k_new"].stat().st_mtime
    out = trim(tmp_path, 0)
    assert out["cache_over_budget"] and entries(tmp_path) == [made["k_old"]]
    leases.release()
    trim(tmp_path, 0)
    assert entries(tmp_path) == []
    # a holder arriving after the eviction finds nothing, and holds the copy fetched anew
    assert not leases.hold(made["k_old"])
    made["k_old"].mkdir()
    assert leases.hold(made["k_old"])
    leases.release()


def test_an_entry_held_by_another_process_is_not_evicted(tmp_path):
    made = fake_cache(tmp_path)
    holder = ("import sys; from pathlib import Path; from fpgs_flow.engine.worker_cache import Leases\n"
              "leases = Leases(); assert leases.hold(Path(sys.argv[1])); print('held', flush=True); sys.stdin.readline()")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", holder, str(made["blob_b"])], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "held"
        out = trim(tmp_path, 0)
        assert out["cache_over_budget"] and entries(tmp_path) == [made["blob_b"]]
        assert made["blob_b"].read_bytes() == b"b" * 300
    finally:
        proc.stdin.close()
        proc.wait(timeout=30)
    assert trim(tmp_path, 0)["evicted_entries"] == 1 and entries(tmp_path) == []


@pytest.mark.parametrize("text, n", [("123", 123), ("50GB", 50 * 10**9), ("500MiB", 500 * 2**20), ("1.5 g", 1_500_000_000),
                                     ("0", 0), ("2TiB", 2 * 2**40)])
def test_a_budget_is_bytes_or_a_number_with_a_unit(text, n):
    assert parse_size(text) == n


@pytest.mark.parametrize("text", ["-1", "50 parsecs", "GB", "1e9", "5,000"])
def test_a_bad_budget_is_one_line_naming_the_variable(monkeypatch, text):
    monkeypatch.setenv(BUDGET_ENV, text)
    with pytest.raises(UserInputError, match=f"^{BUDGET_ENV}=") as err:
        cache_budget()
    assert "\n" not in str(err.value)
    monkeypatch.delenv(BUDGET_ENV)
    assert cache_budget() is None


def remote_digests(s3, prefix: str, keys: set[str]) -> dict[str, tuple[str, str]]:
    """{stage[partition]: (key, outputs digest)} of the commit records of ``keys``."""
    fs = s3.fs()
    out = {}
    for name in sorted(fs.glob(f"{s3.bucket}/{prefix}/artifacts/*/*/*/_meta.json")):
        m = json.loads(fs.cat_file(name))
        if m["key"] in keys:
            out[f"{m['stage']}[{name.split('/')[-3]}]"] = (m["key"], m["outputs_digest"])
    return out


def test_a_tiny_budget_evicts_a_finished_tasks_inputs_and_a_later_task_fetches_them_again(tmp_path, monkeypatch):
    path = make_pipeline(tmp_path / "project")
    path.write_text(path.read_text().replace("scale: 2", "scale: 3"))
    assert run_pipeline(load_pipeline(path), workers=0).ok
    expected = artifact_digests(path.parent / "ws")  # the bytes of a local run of the changed pipeline
    source_bytes = next((path.parent / "ws/artifacts/source").rglob("values.json")).stat().st_size
    path.write_text(path.read_text().replace("scale: 3", "scale: 2"))
    cache = tmp_path / "cache"
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(cache))
    monkeypatch.setenv(BUDGET_ENV, "1")  # every entry no task holds goes after each task
    with s3_server() as s3:
        url = f"s3://{s3.bucket}/evicted"
        first = run_pipeline(load_pipeline(path, workspace=url), workers=0)
        assert first.ok, first.errors
        record = json.loads(s3.fs().cat_file(f"{s3.bucket}/evicted/runs/{first.run_id}.json"))
        moved = {t: r["transfer"] for t, r in record["tasks"].items() if r.get("status") == "executed"}
        # merge's inputs pushed out the source that the blocks read; the run record says what went
        assert moved["merge[_]"]["evicted_entries"] >= 1 and moved["merge[_]"]["evicted_bytes"] > 0
        assert any(m.get("cache_over_budget") for m in moved.values())  # what a task held was over 1 byte
        source_key = record["tasks"]["source[_]"]["key"]
        copies = [p for p in entries(cache) if "/artifacts/" in str(p)]
        assert copies and not [p for p in copies if p.name == source_key]
        # the commit records (and so keys and digests) hold no eviction
        meta = json.loads(s3.fs().cat_file(f"{s3.bucket}/evicted/artifacts/merge/_/{record['tasks']['merge[_]']['key']}/_meta.json"))
        assert set(meta["transfer"]) == {"downloaded_bytes", "uploaded_bytes"}
        # new blocks read the evicted source: fetched again, checked against its digest, the same bytes as locally
        path.write_text(path.read_text().replace("scale: 2", "scale: 3"))
        again = run_pipeline(load_pipeline(path, workspace=url), workers=0)
        assert again.ok, again.errors
        assert "source[_]" not in executed(again) and len(executed(again)) == 6
        record = json.loads(s3.fs().cat_file(f"{s3.bucket}/evicted/runs/{again.run_id}.json"))
        blocks = [r["transfer"]["downloaded_bytes"] for t, r in record["tasks"].items() if t.startswith("blocks[")]
        assert len(blocks) == 3 and sum(blocks) >= source_bytes
        assert remote_digests(s3, "evicted", {k for k, _ in expected.values()}) == expected


def test_threads_fetching_and_trimming_at_once_never_lose_an_entry_they_hold(tmp_path):
    import threading
    import uuid

    group = tmp_path / "inputs"
    group.mkdir()
    errors: list[str] = []

    def task(n: int) -> None:
        for i in range(40):
            leases = Leases()
            try:
                path = group / f"e{(n + i) % 5}"
                if not leases.hold(path):  # as _blob fetches: made under a dot-name, held, then named
                    tmp = group / f".e.get-{uuid.uuid4().hex[:6]}"
                    tmp.write_bytes(path.name.encode() * 100)
                    leases.hold(tmp)
                    if not leases.moved(tmp, path) and not leases.hold(path):
                        errors.append(f"{path}: neither made nor found")
                    tmp.unlink(missing_ok=True)
                trim(tmp_path, 0)
                if path.read_bytes() != path.name.encode() * 100:
                    errors.append(f"{path}: changed while held")
            except OSError as exc:
                errors.append(f"{exc}")
            finally:
                leases.release()

    threads = [threading.Thread(target=task, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    trim(tmp_path, 0)
    assert entries(tmp_path) == [] and not list(group.iterdir())
