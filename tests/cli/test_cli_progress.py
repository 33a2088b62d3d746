"""Progress when the output is not a terminal (a log file, a batch job):
plain timed lines, since a live bar prints nothing there until it stops."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from fpgs_flow.cli.progress import ProgressLines, RichReporter
from support.engine_pipelines import make_pipeline

FPGS = [sys.executable, "-m", "fpgs_flow.cli"]
HERE = Path(__file__).resolve().parents[1] / "support"


def test_progress_lines_are_throttled_per_key_and_always_show_the_end():
    now = [0.0]
    out: list[str] = []
    lines = ProgressLines(out.append, interval=30.0, clock=lambda: now[0])
    for step in range(10):
        now[0] = step * 10.0  # every 10 s: a line only every 30 s
        lines.update("lift[chunk=0]", (step + 1) / 10, f"view {step + 1}/10")
    lines.update("render[chunk=1]", 0.5, "half")  # another task: its own clock
    assert out == ["lift[chunk=0]  10% view 1/10", "lift[chunk=0]  40% view 4/10", "lift[chunk=0]  70% view 7/10",
                   "lift[chunk=0] 100% view 10/10", "render[chunk=1]  50% half"]


def test_a_run_logged_to_a_file_shows_its_tasks_progress(tmp_path):
    path = make_pipeline(tmp_path, blocks=1, steps=3, sleep=0.05)
    env = dict(os.environ, PYTHONPATH=str(HERE))
    out = subprocess.run(FPGS + ["run", str(path)], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "blocks[block=b000]  33% step 1/3" in out.stderr  # the first line of a task, then its end
    assert "blocks[block=b000] 100% step 3/3" in out.stderr
    quiet = subprocess.run(FPGS + ["run", str(path), "--force", "blocks", "--no-progress"], env=env,
                           capture_output=True, text=True)
    assert quiet.returncode == 0 and "% step" not in quiet.stderr


def test_a_data_command_logged_to_a_file_shows_progress(tmp_path):
    out = subprocess.run(FPGS + ["synth", "city", "--size", "tiny", "--out", str(tmp_path / "city")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if "%" in ln]
    assert lines and lines[-1].startswith("100%"), out.stderr


def test_logged_progress_and_task_lines_are_not_wrapped(monkeypatch):
    import io
    from types import SimpleNamespace

    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    rep = RichReporter(enabled=True)
    task_id = "render_stylized_chunks[chunk=c000of008,style=sunset]"
    rep.task_progress(task_id, 0.09, "rendered test_0000 (1/11) " + "x" * 80)
    rep.task_finished(SimpleNamespace(id=task_id, stage="render_stylized_chunks", reason="new"), "executed",
                      {"seconds": 12.5})
    lines = err.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith(task_id + "   9% rendered") and lines[1].endswith("12.5 s (new)")
