"""The help text reads well at 80 columns: typer and rich reflow a paragraph to the terminal's width, so a
docstring's or help string's own hard line break reaches the terminal as a sentence cut mid-way. Every
command's and group's `--help` is rendered, and a line that stops (after a comma, inside an open
parenthesis or anywhere else) although the next word would still have fitted on it fails the test."""

from __future__ import annotations

import re

import pytest
import typer
import typer.rich_utils
from typer.testing import CliRunner

from fpgs_flow.cli.app import app

WIDTH = 80
BORDERS = "│╭╮╰╯─"


def _command_paths() -> list[list[str]]:
    """The argv prefix of every command and group under the app, the app itself first."""
    paths: list[list[str]] = []

    def walk(cmd: object, prefix: list[str]) -> None:
        paths.append(prefix)
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):  # a group (typer ships its own click)
            walk(sub, prefix + [name])

    walk(typer.main.get_command(app), [])
    return paths


def render_help(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> str:
    """`fpgs-flow ARGV --help` as an 80-column terminal shows it (rich sizes its console from
    typer's TERMINAL_WIDTH, read at import, else from COLUMNS)."""
    monkeypatch.setattr(typer.rich_utils, "MAX_WIDTH", WIDTH)
    monkeypatch.setenv("COLUMNS", str(WIDTH))
    res = CliRunner().invoke(app, argv + ["--help"], terminal_width=WIDTH)
    assert res.exit_code == 0, (argv, res.output)
    return res.output


def _cells(line: str) -> list[tuple[int, str]]:
    """(start column, text) of each cell of a rendered line: the text between panel borders, cut at
    runs of two or more spaces (rich pads table columns that way)."""
    inner = "".join(" " if ch in BORDERS else ch for ch in line)
    return [(m.start(), m.group()) for m in re.finditer(r"\S+(?: \S+)*", inner)]


def _right_limit(line: str) -> int:
    """The column where text on this line must stop (exclusive): the panel's right border less its
    one-space padding, else the terminal's width less the same padding."""
    border = line.rstrip().rfind("│")
    return border - 1 if border > 0 else WIDTH - 1


TYPER_ITEMS = ("[default:", "[required]", "[env var:")  # typer sets these apart from the help text


def hard_breaks(text: str) -> list[str]:
    """Lines of a paragraph that stop although the first word of the line that continues the same
    cell would still have fitted on them: a break the source made, not the width. Those ending after
    a comma or inside an open parenthesis, the sentence cut mid-way, are the cases seen; any other
    such break is the same defect and is reported too."""
    lines = text.splitlines()
    bad: list[str] = []
    for i, line in enumerate(lines[:-1]):
        cells, nxt = _cells(line), _cells(lines[i + 1])
        if not cells or not nxt or nxt[0][0] != cells[-1][0]:
            continue  # the next line does not go on in the same column: a new row or paragraph
        start, last = cells[-1]
        word = nxt[0][1].split(" ")[0]
        if nxt[0][1].startswith(TYPER_ITEMS):
            continue
        if len(word) + 1 <= _right_limit(line) - (start + len(last)):
            bad.append(f"{line.rstrip()}\n{lines[i + 1].rstrip()}")
    return bad


def test_the_check_finds_a_hard_break_and_passes_a_reflowed_paragraph(monkeypatch):
    """The check itself: a docstring with its own line break inside a parenthesis fails it; the same
    words as one paragraph, wrapped by rich wherever the width ends, pass."""
    words = "What it would execute and why (new, params changed, input changed, code version changed, upstream changed)."
    broken = typer.Typer(add_completion=False)

    @broken.command()
    def plan() -> None:
        """What it would execute and why (new,
        params changed, input changed, code version changed, upstream changed)."""

    @broken.command()
    def other() -> None:
        pass

    reflowed = typer.Typer(add_completion=False)
    reflowed.command("plan", help=words)(lambda: None)
    reflowed.command("other")(lambda: None)

    monkeypatch.setattr(typer.rich_utils, "MAX_WIDTH", WIDTH)
    for cli, expect_bad in ((broken, True), (reflowed, False)):
        for argv in ([], ["plan"]):
            out = CliRunner().invoke(cli, argv + ["--help"], terminal_width=WIDTH).output
            assert "changed)." in out
            assert bool(hard_breaks(out)) is (expect_bad and argv == []), out  # a command's own page joins its first paragraph


@pytest.mark.parametrize("argv", _command_paths(), ids=lambda a: " ".join(a) or "fpgs-flow")
def test_help_has_no_mid_sentence_break_at_80_columns(argv, monkeypatch):
    out = render_help(argv, monkeypatch)
    assert max(len(line) for line in out.splitlines()) <= WIDTH, out  # rendered at the width asked for
    bad = hard_breaks(out)
    assert not bad, "help cut mid-sentence by a line break in its source:\n" + "\n\n".join(bad)


def test_every_command_is_checked():
    """The walk reaches the nested groups' commands, so a new command is checked without listing it."""
    names = {" ".join(p) for p in _command_paths()}
    assert {"", "plan", "batch-stylize", "import-ply", "ingest", "synth"} <= names
    assert any(n.startswith("ingest ") for n in names) and any(n.startswith("synth ") for n in names)
