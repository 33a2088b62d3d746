"""The hostile round (tools/hostile_round.py) kept alive in CI: its quick
subset (a dozen cases from every class that fits in about a minute) must end
with every count at zero. The whole round (about 300 cases, 15 minutes or
more on 2 cores) runs only when FPGS_FLOW_HOSTILE_ROUND=full is set."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = ROOT.parent / "shared" / "weights"
needs_weights = pytest.mark.skipif(not (os.environ.get("FPGS_FLOW_WEIGHTS") or WEIGHTS.is_dir()),
                                   reason="needs the style networks (FPGS_FLOW_WEIGHTS or ../shared/weights)")
COUNTS = ("tracebacks", "unrecoverable", "stale_results", "deleted_user_files", "hostile_files_over_2s", "hangs",
          "multi_line_errors", "running_left", "wrote_on_refusal", "expectations")


def _round(scratch: Path, *args: str, timeout: float) -> tuple[int, list[dict], dict]:
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "hostile_round.py"), "--scratch", str(scratch), *args],
                         capture_output=True, text=True, timeout=timeout)
    lines = [json.loads(ln) for ln in out.stdout.splitlines() if ln.startswith("{")]
    assert lines and lines[-1].get("summary"), out.stdout[-2000:] + out.stderr[-2000:]
    return out.returncode, [ln for ln in lines if "case" in ln], lines[-1]


def _failures(cases: list[dict]) -> str:
    return "\n".join(f"{c['case']}: {c['cmd']}: {c['problems']}" for c in cases if c["problems"])


def test_case_list_covers_every_class_and_quick_picks_from_them():
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "hostile_round.py"), "--scratch", "/nonexistent", "--list"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rows = [ln.split(None, 1) for ln in out.stdout.splitlines()[:-1]]
    classes = {cls for cls, _ in rows}
    assert {"kill", "locks", "read-only", "permissions", "full-disk", "network", "pipeline-file", "knob", "same-size",
            "input-closure", "reproducible", "bad-data", "clean"} <= classes
    names = [name for _, name in rows]
    assert len(names) == len(set(names)) >= 200
    # every numbered item of issue 37's "What failed" has its cases
    for item in range(1, 11):
        assert any(n.startswith(f"item{item}:") or f" item{item}:" in n for n in names), item


@needs_weights
def test_quick_round_has_no_failures(tmp_path):
    rc, cases, summary = _round(tmp_path / "round", "--quick", "--jobs", "3", timeout=900)
    assert summary["cases"] == len(cases) >= 10
    assert {c["class"] for c in cases} >= {"pipeline-file", "knob", "kill", "same-size", "bad-data", "clean"}
    assert all(summary[k] == 0 for k in COUNTS), (summary, _failures(cases))
    assert rc == 0, _failures(cases)


@pytest.mark.slow
@needs_weights
@pytest.mark.skipif(os.environ.get("FPGS_FLOW_HOSTILE_ROUND") != "full", reason="the whole round: FPGS_FLOW_HOSTILE_ROUND=full")
def test_full_round_has_no_failures(tmp_path):
    rc, cases, summary = _round(tmp_path / "round", timeout=7200)
    assert rc == 0, _failures(cases)
