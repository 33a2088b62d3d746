"""A workspace on an object store (issue 36), against a real S3 protocol
server (moto's server mode): the same artifacts as on disk, commits that a
killed or racing writer cannot break, the lock, verify / resume, and one
line for a bad URL or a store that does not answer."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support.dask_cluster import can_hide_folders, local_dask
from support.engine_pipelines import REPO, artifact_digests, executed, make_pipeline
from support.s3_server import SECRET_KEY, s3_server

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.engine.lock import WorkspaceLocked
from fpgs_flow.engine.objectstore import Location, read_json
from fpgs_flow.engine.remote_artifacts import RemoteArtifactStore
from fpgs_flow.engine.remote_lock import RemoteWorkspaceLock, holds

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]


@pytest.fixture(scope="module")
def s3():
    with s3_server() as server:
        yield server


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """This process's own cache and memo folders (not the machine's)."""
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(tmp_path / "client-cache"))
    return tmp_path / "client-cache"


def remote_digests(s3, prefix: str) -> dict[str, tuple[str, str]]:
    """{stage[partition]: (key, outputs digest)} from the commit records."""
    fs = s3.fs()
    out = {}
    for name in sorted(fs.glob(f"{s3.bucket}/{prefix}/artifacts/*/*/*/_meta.json")):
        m = json.loads(fs.cat_file(name))
        out[f"{m['stage']}[{name.split('/')[-3]}]"] = (m["key"], m["outputs_digest"])
    return out


def test_workers_sharing_no_folder_build_the_same_artifacts_as_a_local_run(s3, tmp_path, cache):
    path = make_pipeline(tmp_path / "project")
    local = run_pipeline(load_pipeline(path), workers=0)
    assert local.ok
    # the credentials as a user may write them in pipeline.yaml: they must be written nowhere
    text = path.read_text().replace("workspace: ws", "workspace: s3://{b}/city\nstorage_options: {{key: {k}, secret: {s}}}".format(
        b=s3.bucket, k=os.environ["AWS_ACCESS_KEY_ID"], s=SECRET_KEY))
    path.write_text(text)
    # each worker in a folder of its own, with its own copy of the plugin module (as a cluster's image has it)
    dirs = []
    for i in range(2):
        d = tmp_path / f"worker{i}"
        d.mkdir()
        shutil.copy(path.parent / "engine_stages.py", d)
        dirs.append(d)
    env = {k: v for k, v in os.environ.items() if k != "FPGS_FLOW_CACHE"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(dirs[0])])
    # the workers see the client's project (its style images) and cache as empty folders, where the machine allows
    hide = [path.parent, cache] if can_hide_folders() else None
    cache.mkdir(parents=True, exist_ok=True)
    with local_dask(tmp_path, env, n_workers=2, worker_dirs=dirs, hide=hide) as cluster:
        if hide:
            from distributed import Client

            with Client(cluster.address) as c:
                seen = c.run(os.listdir, str(path.parent))
                assert len(seen) == 2 and all(v == [] for v in seen.values()), seen
        res = run_pipeline(load_pipeline(path), address=cluster.address)
        assert res.ok, res.errors
        assert len(executed(res)) == 7
        again = run_pipeline(load_pipeline(path), address=cluster.address)
        assert executed(again) == [] and again.ok
    assert remote_digests(s3, "city") == artifact_digests(path.parent / "ws")
    # the workers fetched what their tasks read into their own folders: artifacts, and the style images shipped
    fetched = [p for d in dirs for p in d.rglob("fpgs-flow-cache/workspaces/*/artifacts/*/*/*/_meta.json")]
    assert fetched, "no worker fetched an input into its own cache"
    styles = {p.read_bytes() for d in dirs for p in d.rglob("fpgs-flow-cache/trees/*/*.png")}
    assert styles == {b"red-image", b"blue-image-data"}
    # the client's disk holds the memo folder only: no artifact, lock or record
    assert not list(cache.rglob("_meta.json")) and not list(cache.rglob("*.lock"))
    fs = s3.fs()
    for name in fs.find(f"{s3.bucket}/city"):
        assert SECRET_KEY.encode() not in fs.cat_file(name), f"{name} holds the secret key"
    record = json.loads(fs.cat_file(f"{s3.bucket}/city/runs/{res.run_id}.json"))
    moved = [t.get("transfer") for t in record["tasks"].values() if t.get("status") == "executed"]
    assert all(m and m["uploaded_bytes"] > 0 for m in moved)
    assert sum(m["downloaded_bytes"] for m in moved) > 0
    # and each task's resident memory, measured in the worker that ran it (engine/memory.py)
    peaks = [t["memory"]["peak_rss_bytes"] for t in record["tasks"].values() if t.get("status") == "executed"]
    assert len(peaks) == 7 and min(peaks) > 0


def test_an_attempt_without_a_commit_record_is_never_taken_as_done(s3, tmp_path, cache):
    path = make_pipeline(tmp_path / "project")
    url = f"s3://{s3.bucket}/partial"
    first = run_pipeline(load_pipeline(path, workspace=url), workers=0)
    before = remote_digests(s3, "partial")
    fs = s3.fs()
    # a writer killed after its uploads, before its commit: its objects stay, its record does not
    meta_name = next(n for n in fs.find(f"{s3.bucket}/partial/artifacts/merge") if n.endswith("_meta.json"))
    fs.rm(meta_name)
    p = load_pipeline(path, workspace=url)
    rows = {(r.stage, r.partition): r.state for r in __import__("fpgs_flow.engine.workspace_contents", fromlist=["x"]).pipeline_status(p)}
    assert rows[("merge", "_")] == "missing"
    res = run_pipeline(p, workers=0)
    assert executed(res) == ["merge[_]"] and first.ok
    assert remote_digests(s3, "partial") == before
    # the orphan attempt was deleted under the lock: one attempt per artifact is left
    key_dir = meta_name.rsplit("/", 1)[0]
    assert len([n for n in fs.ls(key_dir, refresh=True) if n.rsplit("/", 1)[-1].startswith("a-")]) == 1


def test_two_attempts_at_one_key_never_mix(s3, tmp_path):
    ws = Location(f"s3://{s3.bucket}/race")
    art = RemoteArtifactStore(ws).path("st", "_", "k" * 32)
    fs = s3.fs()
    metas = []
    for n in range(2):
        d = tmp_path / f"attempt{n}"
        d.mkdir()
        (d / "out.txt").write_text(f"attempt {n}")
        import hashlib

        metas.append({"key": "k" * 32, "outputs_files": {"out.txt": hashlib.sha256(f"attempt {n}".encode()).hexdigest()}})
        committed, sent = RemoteArtifactStore.commit(art, d, metas[-1])
        assert committed == (n == 0) and sent == len(f"attempt {n}")
    record = read_json(art / "_meta.json")
    attempts = [n.rsplit("/", 1)[-1] for n in fs.ls(art.path, refresh=True) if "/a-" in n]
    assert attempts == [record["attempt"]], "the loser's objects were left beside the winner's"
    assert fs.cat_file(f"{art.path}/{record['attempt']}/out.txt") == b"attempt 0"
    # a forced rebuild swaps the record (If-Match) and then deletes the old attempt
    assert RemoteArtifactStore.commit(art, tmp_path / "attempt1", metas[1], replace=True)[0]
    record = read_json(art / "_meta.json")
    assert [n.rsplit("/", 1)[-1] for n in fs.ls(art.path, refresh=True) if "/a-" in n] == [record["attempt"]]
    assert fs.cat_file(f"{art.path}/{record['attempt']}/out.txt") == b"attempt 1"


def test_one_run_per_workspace_and_a_stale_lock_is_taken_over(s3):
    ws = Location(f"s3://{s3.bucket}/locked")
    with RemoteWorkspaceLock(ws, heartbeat_s=0.2) as first:
        with pytest.raises(WorkspaceLocked, match=f"workspace s3://{s3.bucket}/locked is in use by pid {os.getpid()}"):
            RemoteWorkspaceLock(ws).__enter__()
        assert holds(ws, first.token)
    assert not holds(ws, first.token) and read_json(ws / ".lock") is None
    # a holder that died without releasing: its heartbeat stops, the lock goes stale and is taken over
    dead = RemoteWorkspaceLock(ws, heartbeat_s=3600)
    dead.__enter__()
    dead._stop.set()
    time.sleep(1.2)
    with RemoteWorkspaceLock(ws, stale_after_s=1.0) as second:
        assert holds(ws, second.token) and not holds(ws, dead.token)
    assert dead._tag is not None


def test_verify_names_a_garbage_object_and_resume_rebuilds_exactly_that_artifact(s3, tmp_path, cache):
    path = make_pipeline(tmp_path / "project")
    url = f"s3://{s3.bucket}/verified"
    assert run_pipeline(load_pipeline(path, workspace=url), workers=0).ok
    before = remote_digests(s3, "verified")
    fs = s3.fs()
    victim = next(n for n in fs.find(f"{s3.bucket}/verified/artifacts/blocks") if n.endswith("result.json"))
    env = {k: v for k, v in os.environ.items()}
    # status reads the store: every row built, with the bytes its task moved
    out = subprocess.run(FPGS + ["status", str(path), "--json", "--workspace", url], capture_output=True, text=True, env=env)
    rows = json.loads(out.stdout)
    assert {r["state"] for r in rows} == {"done"} and all(r["transfer"]["uploaded_bytes"] > 0 for r in rows)
    assert any(r["transfer"]["downloaded_bytes"] > 0 for r in rows)
    fs.pipe_file(victim, b"garbage")
    out = subprocess.run(FPGS + ["verify", str(path), "--workspace", url], capture_output=True, text=True, env=env)
    assert out.returncode == 1, out.stderr
    assert f"s3://{victim}" in out.stdout and "differs" in out.stdout, out.stdout
    res = run_pipeline(load_pipeline(path, workspace=url), workers=0, mode="resume")
    label = victim.split("/")[-4]
    assert executed(res) == [f"blocks[{label}]"]
    assert remote_digests(s3, "verified") == before


@pytest.fixture()
def authenticating(s3):
    """The server checks signatures for the duration (moto's IAM emulation:
    a key it never issued is refused as on AWS), then trusts every key again."""
    import requests

    requests.post(f"{s3.endpoint}/moto-api/reset-auth", data=b"0", timeout=10).raise_for_status()
    try:
        yield
    finally:
        requests.post(f"{s3.endpoint}/moto-api/reset-auth", data=b"inf", timeout=10).raise_for_status()


WRONG_SECRET = "fpgs-flow-wrong-secret-never-shown"


@pytest.mark.parametrize("case", ["missing bucket", "no answer", "wrong credentials"])
def test_a_store_that_cannot_be_used_is_one_line_naming_the_url(s3, tmp_path, case, request):
    path = make_pipeline(tmp_path / "project")
    env = dict(os.environ, FPGS_FLOW_CACHE=str(tmp_path / "c"))
    if case == "missing bucket":
        url = "s3://no-such-bucket-fpgs/ws"
        extra = ""
    elif case == "wrong credentials":  # a key the store never issued, as from a stale profile
        request.getfixturevalue("authenticating")
        url = f"s3://{s3.bucket}/denied"
        extra = ""
        env.update(AWS_ACCESS_KEY_ID="AKIAFPGSFLOWWRONGKEY", AWS_SECRET_ACCESS_KEY=WRONG_SECRET)
    else:  # nothing listens there: a short timeout and no retries, as a user would set for a flaky store
        from support.dask_cluster import free_port

        url = "s3://bucket/ws"
        extra = ("storage_options: {endpoint_url: 'http://127.0.0.1:%d', config_kwargs: {connect_timeout: 1, "
                 "read_timeout: 1, retries: {max_attempts: 1}}}\n" % free_port())
    path.write_text(path.read_text().replace("workspace: ws", f"workspace: {url}\n{extra}"))
    t0 = time.time()
    out = subprocess.run(FPGS + ["run", str(path), "--workers", "0", "--no-progress"], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert url in lines[0] and "Traceback" not in out.stderr, lines[0]
    assert SECRET_KEY not in out.stderr + out.stdout and WRONG_SECRET not in out.stderr + out.stdout
    if case == "wrong credentials":
        assert "access denied" in lines[0], lines[0]
    assert time.time() - t0 < 60


def test_publish_copies_from_a_remote_workspace_to_a_local_folder(s3, tmp_path, cache):
    path = make_pipeline(tmp_path / "project")
    path.write_text(path.read_text() + "publish:\n  out/total.json: merge.total.json\n  out/{style}: styled\n")
    local = run_pipeline(load_pipeline(path), workers=0)
    expected = {k: Path(v).read_bytes() for k, v in ((d, path.parent / d) for d in ("out/total.json", "out/red/styled.json"))}
    assert local.ok
    for d in ("out/total.json", "out/red", "out/blue"):
        (path.parent / d).unlink()
    url = f"s3://{s3.bucket}/published"
    res = run_pipeline(load_pipeline(path, workspace=url), workers=0)
    assert res.ok and set(res.published) >= {str(path.parent / "out/total.json")}
    for rel, data in expected.items():
        got = path.parent / rel
        assert got.is_file() and not got.is_symlink() and got.read_bytes() == data
    # a second run finds the copies current; a file of the user's in the way is left as it is
    shutil.rmtree(path.parent / "out/blue")
    (path.parent / "out/.blue.published-from").unlink()
    (path.parent / "out/blue").write_text("the user's")
    again = run_pipeline(load_pipeline(path, workspace=url), workers=0)
    assert executed(again) == [] and (path.parent / "out/blue").read_text() == "the user's"


BIG_PLUGIN = '''
from fpgs_flow.engine import StageParams, stage


class BigParams(StageParams):
    files: int = 120
    size: int = 250_000


@stage("t_big", version="1", params=BigParams, inputs=["total"], outputs=["store"])
def t_big(ctx):
    """A store of many chunks (deterministic bytes), slow enough to upload to be caught at it."""
    import hashlib

    folder = ctx.output("store")
    folder.mkdir()
    seed = (ctx.inputs["total"] / "total.json").read_bytes()
    for i in range(ctx.params.files):
        block = hashlib.sha256(seed + str(i).encode()).digest()
        (folder / f"c{i:04d}").write_bytes(block * (ctx.params.size // len(block)))
'''
BIG_STAGE = "  - name: big\n    uses: t_big\n    inputs: {total: merge}\n"


def test_a_worker_killed_while_uploading_leaves_nothing_that_status_takes_as_done(s3, tmp_path, cache):
    import threading

    from support.engine_pipelines import make_extended_pipeline

    from fpgs_flow.engine.workspace_contents import pipeline_status

    path = make_extended_pipeline(tmp_path / "project", "big_stages", BIG_PLUGIN, BIG_STAGE)
    assert run_pipeline(load_pipeline(path), workers=0).ok
    expected = artifact_digests(path.parent / "ws")
    url = f"s3://{s3.bucket}/killed"
    fs = s3.fs()
    prefix = f"{s3.bucket}/killed/artifacts/big"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(path.parent)]))
    env.pop("FPGS_FLOW_CACHE", None)
    with local_dask(tmp_path, env, n_workers=2) as cluster:
        from distributed import Client

        box: dict = {}
        runner = threading.Thread(target=lambda: box.update(res=run_pipeline(load_pipeline(path, workspace=url),
                                                                             address=cluster.address)))
        runner.start()
        killed, states = False, []
        with Client(cluster.address) as c:
            while runner.is_alive():
                names = fs.find(prefix) if fs.exists(prefix) else []
                fs.invalidate_cache()
                row = next((r for r in pipeline_status(load_pipeline(path, workspace=url)) if r.stage == "big"), None)
                committed = any(n.endswith("_meta.json") for n in names)
                states.append((row.state if row else None, committed))
                if row is not None and row.state in ("done", "cached"):
                    # listed as built only once committed, and then whole
                    meta = RemoteArtifactStore(Location(url)).previous("big", "_")
                    assert meta is not None and len(meta["outputs_files"]) == 120
                if not killed and not committed and len([n for n in names if "/a-" in n]) >= 5:
                    busy = [w for w, keys in c.processing().items() if any(str(k).startswith("big-") for k in keys)]
                    pids = c.run(os.getpid, workers=busy)
                    for pid in pids.values():
                        os.kill(pid, 9)  # mid-upload: some of the attempt's objects are there, no commit record
                    killed = True
                time.sleep(0.05)
        runner.join()
    assert killed, "the upload finished before it could be interrupted"
    res = box["res"]
    if not res.ok:  # the run may have ended with the worker; resume builds what is missing
        with local_dask(tmp_path, env, n_workers=1) as cluster:
            res = run_pipeline(load_pipeline(path, workspace=url), address=cluster.address, mode="resume")
    assert res.ok, res.errors
    assert remote_digests(s3, "killed") == expected
    out = subprocess.run(FPGS + ["verify", str(path), "--workspace", url], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    # the killed attempt's objects are gone: one attempt is left
    attempts = {n.split("/")[6] for n in fs.find(prefix) if "/a-" in n}
    assert len(attempts) == 1


def test_clean_on_a_store_deletes_only_what_the_pipeline_no_longer_uses(s3, tmp_path, cache):
    path = make_pipeline(tmp_path / "project")
    url = f"s3://{s3.bucket}/cleaned"
    assert run_pipeline(load_pipeline(path, workspace=url), workers=0).ok
    old = remote_digests(s3, "cleaned")
    path.write_text(path.read_text().replace("scale: 2", "scale: 3"))  # new block keys; source keeps its own
    assert run_pipeline(load_pipeline(path, workspace=url), workers=0).ok
    fs = s3.fs()
    fs.pipe_file(f"{s3.bucket}/cleaned/artifacts/notes.txt", b"a user's file")
    out = subprocess.run(FPGS + ["clean", str(path), "--workspace", url], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    now = remote_digests(s3, "cleaned")
    assert now["source[_]"] == old["source[_]"] and len(now) == 7
    assert all(now[k] != old[k] for k in now if k.startswith("blocks["))
    assert "removed 6 artifact folder(s)" in out.stderr and "notes.txt" in out.stderr
    assert fs.cat_file(f"{s3.bucket}/cleaned/artifacts/notes.txt") == b"a user's file"
    assert fs.find(f"{s3.bucket}/cleaned/inputs")  # the client's files its tasks read
    out = subprocess.run(FPGS + ["clean", str(path), "--all", "--workspace", url], capture_output=True, text=True)
    assert out.returncode == 0 and remote_digests(s3, "cleaned") == {}
    fs.invalidate_cache()
    assert fs.find(f"{s3.bucket}/cleaned/inputs") == [] and "shipped input file(s)" in out.stderr
    # the client's memo of what it sent is void now: the next run sends its files again
    res = run_pipeline(load_pipeline(path, workspace=url), workers=0)
    assert res.ok, res.errors
    fs.invalidate_cache()
    assert fs.find(f"{s3.bucket}/cleaned/inputs") and remote_digests(s3, "cleaned") == now


def test_a_memo_of_shipped_files_is_trusted_only_for_its_generation_of_inputs(s3, tmp_path):
    from fpgs_flow.engine.hashing import FingerprintCache
    from fpgs_flow.engine.shipping import Shipper, empty_inputs

    ws = Location(f"s3://{s3.bucket}/generations")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "a.txt").write_text("a file of the client's")
    memo = tmp_path / "shipped.json"

    def ship() -> int:
        shipper = Shipper(ws, FingerprintCache(tmp_path / "fp.json"), memo)
        shipper.ship({"root": str(tmp_path / "data")})
        shipper.save()
        return shipper.uploaded_bytes

    assert ship() > 0 and ship() == 0  # sent once; the memo spares the question
    assert empty_inputs(ws) >= 2  # the file and the folder's listing
    assert ship() > 0  # the memo named objects of the old generation: asked and sent again
    assert ship() == 0


def test_a_run_that_loses_the_store_ends_within_its_timeout_and_keeps_what_it_committed(s3, tmp_path, cache):
    from support.s3_server import PausableProxy

    port = int(s3.endpoint.rsplit(":", 1)[1])
    proxy = PausableProxy(port)
    path = make_pipeline(tmp_path / "project", sleep=1.5)
    url = f"s3://{s3.bucket}/outage"
    options = ("storage_options: {endpoint_url: 'http://127.0.0.1:%d', config_kwargs: {connect_timeout: 2, "
               "read_timeout: 2, retries: {max_attempts: 1}}}\n" % proxy.port)
    path.write_text(path.read_text().replace("workspace: ws", f"workspace: {url}\n{options}"))
    env = dict(os.environ, FPGS_FLOW_CACHE=str(tmp_path / "c"), FPGS_FLOW_LOCK_STALE_S="3", FPGS_FLOW_LOCK_HEARTBEAT_S="1",
               FPGS_FLOW_STORE_TIMEOUT_S="8")
    run = subprocess.Popen(FPGS + ["run", str(path), "--workers", "0", "--no-progress"], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    fs = s3.fs()
    deadline = time.time() + 90
    while not fs.glob(f"{s3.bucket}/outage/artifacts/blocks/*/*/_meta.json") and time.time() < deadline:
        time.sleep(0.1)
        fs.invalidate_cache()
    proxy.paused.set()  # the store stops answering while blocks are being built
    t0 = time.time()
    _, err = run.communicate(timeout=120)
    ended = time.time() - t0
    proxy.paused.clear()
    assert run.returncode != 0 and ended < 8 + 20, (ended, err)  # the configured timeout, and the run's own end
    assert "Traceback" not in err and SECRET_KEY not in err, err
    assert any(f"127.0.0.1:{proxy.port}" in line or url in line for line in err.splitlines()), err
    # what was committed before the outage is intact, and resume builds the rest
    committed = remote_digests(s3, "outage")
    assert committed and "source[_]" in committed
    time.sleep(3.5)  # the lock the run could not release goes stale (3 s here, 60 s by default)
    out = subprocess.run(FPGS + ["resume", str(path), "--workers", "0", "--no-progress"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    after = remote_digests(s3, "outage")
    assert all(after[k] == v for k, v in committed.items()) and len(after) == 7


def test_a_shipped_file_is_recorded_as_the_client_names_it_and_read_where_it_is(tmp_path):
    from fpgs_flow.recorded_paths import RecordedPaths, aliased, resolve_recorded

    client, here = tmp_path / "client" / "project", tmp_path / "worker" / "trees" / "ab12"
    (here / "ds").mkdir(parents=True)
    paths = RecordedPaths(project=client, workspace=tmp_path / "worker" / "ws")
    with aliased([(str(client), str(here))]):
        recorded = paths.record(here / "ds" / "img.png", tmp_path / "worker" / "ws" / "artifacts" / "a")
        assert recorded == "project:ds/img.png"  # what a local run records: the artifact is the same bytes
        assert resolve_recorded(recorded, tmp_path, client) == here / "ds" / "img.png"
    assert resolve_recorded(recorded, tmp_path, client) == client / "ds" / "img.png"


GAUSS_PLUGIN = '''
from fpgs_flow.engine import StageParams, stage


@stage("t_gauss", version="1", inputs=["total"], outputs={"store": "gaussians"})
def t_gauss(ctx):
    """A small Gaussian store (the viewer and export read it)."""
    from fpgs_flow.gaussians.synthetic import random_gaussians

    random_gaussians(300, sh_degree=1, seed=3).to_store(ctx.output("store"), chunk_rows=128)
'''
GAUSS_STAGE = "  - name: scene\n    uses: t_gauss\n    inputs: {total: merge}\n"


def test_view_and_export_read_a_store_from_an_s3_workspace(s3, tmp_path, cache):
    from support.engine_pipelines import make_extended_pipeline

    from fpgs_flow.viewer.discover import find_content

    path = make_extended_pipeline(tmp_path / "project", "gauss_stages", GAUSS_PLUGIN, GAUSS_STAGE)
    local = run_pipeline(load_pipeline(path), workers=0)
    url = f"s3://{s3.bucket}/viewed"
    assert local.ok and run_pipeline(load_pipeline(path, workspace=url), workers=0).ok
    content = find_content(path, workspace=url)
    assert content.original.is_dir() and not str(content.original).startswith("s3:")
    key_dir = next(n for n in s3.fs().find(f"{s3.bucket}/viewed/artifacts/scene") if n.endswith("_meta.json")).rsplit("/", 1)[0]
    outs = []
    for source, name in ((f"s3://{key_dir}/store", "remote.ply"), (str(local.artifacts["scene[_]"] / "store"), "local.ply")):
        out = subprocess.run(FPGS + ["export", source, "--ply", str(tmp_path / name)], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        outs.append((tmp_path / name).read_bytes())
    assert outs[0] == outs[1] and len(outs[0]) > 300 * 50


def test_a_dataset_on_the_store_is_read_by_the_workers_from_there(s3, tmp_path, cache, tiny_city):
    from fpgs_flow.samples.city_pipelines import city_manifest

    fs = s3.fs()
    fs.put(str(tiny_city), f"{s3.bucket}/datasets/tiny_city", recursive=True)
    project = tmp_path / "project"
    project.mkdir()
    (project / "city.yaml").write_text(city_manifest(f"s3://{s3.bucket}/datasets/tiny_city"))
    path = project / "pipeline.yaml"
    path.write_text("workspace: ws\ndataset: city.yaml\nstages:\n  - {name: ingest, uses: ingest}\n")
    local = run_pipeline(load_pipeline(path), workers=0)  # the client's mirror of the dataset, a local workspace
    assert local.ok, local.errors
    mirrors = list(cache.glob("datasets/*/.fpgs-flow-mirror.json"))
    assert len(mirrors) == 1
    dirs = [tmp_path / f"worker{i}" for i in range(2)]
    for d in dirs:
        d.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "FPGS_FLOW_CACHE"}
    env["PYTHONPATH"] = str(REPO)
    hide = [project, cache] if can_hide_folders() else None  # the workers see neither the project nor the client's mirror
    url = f"s3://{s3.bucket}/from-store"
    with local_dask(tmp_path, env, n_workers=2, worker_dirs=dirs, hide=hide) as cluster:
        res = run_pipeline(load_pipeline(path, workspace=url), address=cluster.address)
    assert res.ok, res.errors
    assert remote_digests(s3, "from-store") == artifact_digests(project / "ws")
    # the worker that ran ingest mirrored the dataset itself, from the store: of the project, only the manifest was shipped
    assert [p for d in dirs for p in d.rglob("fpgs-flow-cache/datasets/*/.fpgs-flow-mirror.json")]
    shipped = fs.find(f"{s3.bucket}/from-store/inputs")
    assert [fs.cat_file(n) for n in shipped] == [(project / "city.yaml").read_bytes()]
