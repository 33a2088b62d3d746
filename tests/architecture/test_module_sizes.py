"""Rooms split along their seams: no module of the libraries or the stages
grows past 400 lines (numba kernels excepted: one kernel is one unit)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LIMIT = 400


def test_no_module_over_the_limit():
    too_long = {}
    for folder in ("fpgs_flow", "stages"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "numba" in path.stem:
                continue
            n = len(path.read_text().splitlines())
            if n > LIMIT:
                too_long[path.relative_to(ROOT).as_posix()] = n
    assert not too_long, f"split these along their seams: {too_long}"
