"""The cache's two must-hold cases on the real stages (the tiny synthetic
city): an edit of points3D.bin that keeps its size and mtime re-runs ingest
and everything below it, and a zarr chunk overwritten with garbage is found
by ``verify`` and rebuilt by ``resume``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fpgs_flow.samples.city_pipelines import city_manifest, pipeline_head, stage

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]
ROOT = Path(__file__).resolve().parents[2]

PIPELINE = pipeline_head() + stage("reconstruct", "reconstruct", inputs="manifest: ingest.manifest",
                                  params="iterations: 5, densify_from: 100, sh_degree: 0, checkpoint_every: 0")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(FPGS + list(args), env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                          text=True, timeout=300)


@pytest.fixture
def project(tmp_path: Path, tiny_city: Path) -> Path:
    city = tmp_path / "city"
    shutil.copytree(tiny_city, city)
    (tmp_path / "city.yaml").write_text(city_manifest("city"))
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    out = _cli("run", str(tmp_path / "pipeline.yaml"), "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "2 executed" in out.stderr
    return tmp_path


def _metas(ws: Path, stage: str) -> list[dict]:
    return [json.loads(m.read_text()) for m in sorted((ws / "artifacts" / stage).glob("*/*/_meta.json"))]


def test_same_size_edit_of_points3d_with_its_mtime_restored_reruns_ingest_and_below(project):
    points = next((project / "city" / "sparse").rglob("points3D.bin"))
    st = points.stat()
    data = bytearray(points.read_bytes())
    # the lowest byte of the first point's x (a float64 after the 8-byte count
    # and the 8-byte id): a different, still finite coordinate
    data[16] ^= 0x01
    points.write_bytes(bytes(data))
    os.utime(points, ns=(st.st_atime_ns, st.st_mtime_ns))  # what `touch -r` does
    assert points.stat().st_size == st.st_size and points.stat().st_mtime_ns == st.st_mtime_ns

    plan = _cli("plan", str(project / "pipeline.yaml"))
    assert plan.returncode == 0, plan.stderr
    assert "plan: 2 task(s) would run, 0 cached" in plan.stderr
    out = _cli("run", str(project / "pipeline.yaml"), "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "2 executed, 0 cached" in out.stderr
    # the keys are what a fresh workspace computes
    (project / "fresh.yaml").write_text(PIPELINE.replace("workspace: ws", "workspace: ws_fresh"))
    status = _cli("status", str(project / "fresh.yaml"), "--json")
    assert status.returncode == 0, status.stderr
    fresh_keys = {r["key"] for r in json.loads(status.stdout) if r["stage"] == "ingest"}
    newest = max(_metas(project / "ws", "ingest"), key=lambda m: m["finished"])
    assert fresh_keys == {newest["key"]}
    assert len(_metas(project / "ws", "ingest")) == 2  # the stale artifact is still there, not reused


def test_a_garbage_zarr_chunk_is_found_by_verify_and_repaired_by_resume(project):
    path = str(project / "pipeline.yaml")
    (meta,) = _metas(project / "ws", "reconstruct")
    art = next((project / "ws" / "artifacts" / "reconstruct").glob(f"*/{meta['key']}"))
    chunks = sorted(p for p in (art / "store").rglob("*") if p.is_file() and "/c/" in p.as_posix())
    assert chunks, "the store has no chunk files"
    victim = max(chunks, key=lambda p: p.stat().st_size)
    original = victim.read_bytes()
    victim.write_bytes(os.urandom(len(original)))

    ok = _cli("verify", path)
    assert ok.returncode == 1
    rel = victim.relative_to(art).as_posix()
    assert rel in ok.stdout + ok.stderr
    assert "Traceback" not in ok.stderr

    out = _cli("resume", path, "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "1 executed, 1 cached" in out.stderr
    assert victim.read_bytes() == original  # rebuilt under the same key, byte for byte
    (rebuilt,) = _metas(project / "ws", "reconstruct")
    store_files = {k: v for k, v in meta["outputs_files"].items() if k.startswith("store/")}
    assert {k: v for k, v in rebuilt["outputs_files"].items() if k.startswith("store/")} == store_files
    assert _cli("verify", path).returncode == 0
    assert "0 executed, 2 cached" in _cli("run", path, "--no-progress").stderr
