"""A synthetic dataset is made by its own cached stages, never while a
pipeline loads: killing a run while it generates leaves nothing that a
later command takes as the dataset, and the next run makes it again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]
MANIFEST = ("name: c\nreader: colmap\nroot: ds\nsequences: ['0']\n"
            "references:\n  sunset: styles/sunset/images/*.png\nsynthetic: {kind: city, size: small, seed: 0}\n")
# the style dimension globs the references at load: a half dataset made every command fail there
PIPELINE = "workspace: ws\ndataset: city.yaml\nstages:\n  - name: ingest\n    uses: ingest\n"


def _project(folder: Path) -> Path:
    (folder / "city.yaml").write_text(MANIFEST)
    (folder / "pipeline.yaml").write_text(PIPELINE)
    return folder / "pipeline.yaml"


def _fpgs(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*FPGS, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def test_plan_writes_nothing_and_names_the_stages_that_make_the_dataset(tmp_path):
    _project(tmp_path)
    r = _fpgs("plan", "pipeline.yaml", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and "is not generated yet: `fpgs-flow run` generates it" in line
    assert ".fpgs-flow-samples/ds/pipeline.yaml" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["city.yaml", "pipeline.yaml"]


@pytest.mark.slow
def test_sigkill_during_generation_then_run_makes_the_dataset_whole(tmp_path):
    _project(tmp_path)
    proc = subprocess.Popen([*FPGS, "run", "pipeline.yaml", "--no-progress"], cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    tmp_dirs = tmp_path / ".fpgs-flow-samples" / "ds" / "workspace" / "artifacts" / "synth" / "_"
    deadline = time.monotonic() + 120
    # kill once the synth task has written part of its dataset
    while time.monotonic() < deadline and not any(tmp_dirs.glob(".tmp-*/dataset/images/*.png")):
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    assert proc.poll() is None  # killed inside the generation
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "ds").exists()  # no half dataset where the manifest looks
    # every command still works: plan says what is missing, run makes it
    r = _fpgs("plan", "pipeline.yaml", cwd=tmp_path)
    assert r.returncode == 2 and "is not generated yet" in r.stderr and "Traceback" not in r.stderr
    r = _fpgs("run", "pipeline.yaml", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ds").is_symlink() and len(list((tmp_path / "ds" / "images").glob("*.png"))) == 64
    assert "executed synth" in r.stderr and "executed ingest" in r.stderr
    again = _fpgs("run", "pipeline.yaml", "--no-progress", cwd=tmp_path)
    assert again.returncode == 0 and "0 executed" in again.stderr
