"""Every numeric option of every command refuses a bad value (NaN, infinity,
an empty string, a float for a count, a value past its bounds) in one line
naming the option, before anything runs (issue 37: ``run --workers nan``
printed typer's six-line usage box). The options are found from the
commands' signatures, so one added later without a bound fails here."""

from __future__ import annotations

import inspect
import typing
from collections.abc import Iterator

import pytest
from typer.testing import CliRunner

from fpgs_flow.cli.app import app

runner = CliRunner()

BAD = {int: ["nan", "inf", "", "x", "1e9", "1.5", "99999999999999999999", "-99999999999999999999"],
       float: ["nan", "inf", "-inf", "", "x", "1e400", "-1e400", "1e300", "-1e300"]}


def _numeric_options(typer_app=app, path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], str, type]]:
    for info in typer_app.registered_commands:
        name = info.name or info.callback.__name__.replace("_", "-")
        hints = typing.get_type_hints(info.callback)
        for pname, param in inspect.signature(info.callback).parameters.items():
            kinds = [t for t in (typing.get_args(hints.get(pname)) or (hints.get(pname),)) if t in (int, float)]
            decls = getattr(param.default, "param_decls", None)
            if kinds and decls is not None:  # an option (arguments are paths and names)
                opt = next((d for d in decls if d.startswith("--")), "--" + pname.replace("_", "-"))
                yield (*path, name), opt, kinds[0]
    for group in typer_app.registered_groups:
        yield from _numeric_options(group.typer_instance, (*path, group.name))


OPTIONS = sorted(_numeric_options())


def test_the_commands_have_numeric_options():
    found = {(" ".join(cmd), opt) for cmd, opt, _ in OPTIONS}
    assert {("run", "--workers"), ("run", "--retries"), ("resume", "--workers"), ("render", "--scale"),
            ("stylize", "--temperature"), ("synth city", "--seed")} <= found
    assert len(found) >= 30


@pytest.mark.parametrize(("command", "option", "kind"), OPTIONS, ids=[f"{' '.join(c)} {o}" for c, o, _ in OPTIONS])
def test_a_bad_numeric_value_is_one_line_naming_the_option(command, option, kind, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written: a folder of its own shows it
    for value in BAD[kind]:
        r = runner.invoke(app, [*command, option, value])
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert r.exit_code == 2, (value, r.output)
        assert len(lines) == 1 and lines[0].startswith("error: "), (value, r.output)
        assert option in lines[0], (value, lines[0])
        assert "Traceback" not in r.output and "╭" not in r.output
    assert not any(tmp_path.iterdir())


def test_the_usage_box_is_one_line_for_other_usage_errors_too():
    for args, expect in ((["run", "--no-such-option"], "No such option: --no-such-option"),
                         (["no-such-command"], "No such command 'no-such-command'"),
                         (["synth", "city"], "Missing option '--out'")):
        r = runner.invoke(app, args)
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert r.exit_code == 2 and len(lines) == 1 and expect in lines[0], (args, r.output)


def test_a_bare_command_still_shows_its_help():
    r = runner.invoke(app, ["synth"])
    assert "Usage" in r.output and "city" in r.output
