"""The stages only call the libraries (issue 33): read from the source of
``stages/*.py``, no function registered with ``@stage`` is longer than 40
lines, none wraps a library error by hand (``StageError(str(e))``: the engine
turns a project error into the task's one-line failure), and no line needs a
``type: ignore`` (``ctx.params`` is typed by ``StageContext[Params]``)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

STAGES = sorted((Path(__file__).resolve().parents[2] / "stages").glob("*.py"))
MAX_LINES = 40


def _stage_functions(path: Path) -> list[ast.FunctionDef]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef):
            for d in node.decorator_list:
                f = d.func if isinstance(d, ast.Call) else d
                if (isinstance(f, ast.Name) and f.id == "stage") or (isinstance(f, ast.Attribute) and f.attr == "stage"):
                    out.append(node)
    return out


def test_the_stage_modules_are_found() -> None:
    found = [f.name for p in STAGES for f in _stage_functions(p)]
    assert len(found) >= 25 and {"ingest", "lift", "reconstruct", "render_views"} <= set(found)


@pytest.mark.parametrize("path", STAGES, ids=lambda p: p.name)
def test_stage_functions_are_short(path: Path) -> None:
    long = {f.name: f.end_lineno - f.lineno + 1 for f in _stage_functions(path)
            if f.end_lineno - f.lineno + 1 > MAX_LINES}
    assert not long, f"{path.name}: stage functions over {MAX_LINES} lines: {long}"


@pytest.mark.parametrize("path", STAGES, ids=lambda p: p.name)
def test_no_hand_wrapped_errors_nor_type_ignores(path: Path) -> None:
    text = path.read_text()
    assert "StageError(str(" not in text
    assert "type: ignore" not in text


def test_the_check_sees_a_long_function(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    p = tmp_path / "s.py"
    p.write_text(f"@stage('s', version='1')\ndef s(ctx):\n{body}\n")
    (f,) = _stage_functions(p)
    assert f.end_lineno - f.lineno + 1 > MAX_LINES
