"""Reproducible drive artifacts (issue 37): two clean runs of the 4D chain
(synth -> ingest -> reconstruct_4d -> render_frames) in separate project
folders write byte-identical files under the same keys: no machine path,
time or thread count in any artifact's bytes."""

from __future__ import annotations

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from support.closure_pipelines import DRIVE, DRIVE_SEQUENCE, artifact_files


def test_two_clean_drive_runs_write_byte_identical_artifacts(tmp_path):
    runs = []
    for name in ("one", "two"):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "drive.yaml").write_text(DRIVE.format(workspace="ws", sequence=DRIVE_SEQUENCE))
        res = run_pipeline(load_pipeline(folder / "drive.yaml"))
        assert res.ok, res.errors
        runs.append(artifact_files(folder / "ws"))
    a, b = runs
    assert any(f.startswith("frames/") for f in a) and set(a) == set(b)
    differ = sorted(f for f in a if a[f] != b[f])
    assert not differ, f"these differ between two clean runs: {differ[:8]}"
