"""The command line's one error boundary: the errors a user can cause or fix
(bad input, configuration, a read-only / full / forbidden place) become one
line ``error: ...`` on stderr and an exit code; ``--verbose`` (or
``FPGS_FLOW_VERBOSE=1``) adds the traceback. Those errors are the project's
own types (:mod:`fpgs_flow.errors`: bad input, pipeline, stage and lock
errors) and OSError; anything else, a ValueError or KeyError included, is a
bug and keeps its traceback."""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import typer
from typer.core import TyperGroup

from fpgs_flow.errors import FpgsFlowError
from fpgs_flow.os_failures import with_path

T = TypeVar("T")

USAGE = 2  # usage or configuration error (a failed task exits with 1)
VERBOSE_ENV = "FPGS_FLOW_VERBOSE"

#: What the boundary turns into one line: the errors fpgs-flow raises for the
#: user on purpose (PipelineError, StageError, WorkspaceLocked, UserInputError
#: are FpgsFlowErrors) and the OS's (a missing file, a full disk).
USER_ERRORS: tuple[type[BaseException], ...] = (FpgsFlowError, OSError)


def verbose_requested(argv: list[str] | None = None) -> bool:
    """``--verbose`` / ``-v`` on the command line, or FPGS_FLOW_VERBOSE set."""
    args = sys.argv[1:] if argv is None else argv
    return "--verbose" in args or "-v" in args or os.environ.get(VERBOSE_ENV, "") not in ("", "0")


def message_of(exc: BaseException) -> str:
    """The one line shown for ``exc``."""
    from fpgs_flow.os_failures import plain_os_message

    plain = plain_os_message(exc)
    if plain is not None:
        return plain
    text = str(exc).strip()
    if isinstance(exc, KeyError) and not isinstance(exc, FpgsFlowError):
        text = text.strip("'\"")  # str(KeyError) quotes its message
    return text.splitlines()[0] if text else type(exc).__name__


def fail(message: str, code: int = USAGE) -> NoReturn:
    """Print one clear line to stderr and exit."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def report_error(exc: BaseException, *, verbose: bool | None = None, code: int = USAGE,
                 path: str | Path | None = None) -> NoReturn:
    """Show ``exc`` as one line (after its traceback when verbose) and exit;
    ``path`` is named in a write error that names no file."""
    if path is not None:
        with_path(exc, path)
        _hide_temporary(exc, Path(path))
    if verbose_requested() if verbose is None else verbose:
        traceback.print_exception(exc)
    fail(message_of(exc), code)


def _hide_temporary(exc: BaseException, path: Path) -> None:
    """Outputs are written to a hidden sibling (``.NAME.tmp-*``) and swapped
    in: an error there is shown as one writing ``path``, the user's name."""
    if not isinstance(exc, OSError):
        return
    for attr in ("filename", "filename2"):
        name = getattr(exc, attr)
        if name is None:
            continue
        p = Path(os.fsdecode(name))
        for above in (p, *p.parents):  # the sibling itself, or a file inside the sibling folder
            if above.parent == path.parent and above.name.startswith(f".{path.name}."):
                setattr(exc, attr, str(path / p.relative_to(above)) if above != p else str(path))
                break


@contextlib.contextmanager
def guard(*catch: type[BaseException], code: int = USAGE, path: str | Path | None = None,
          verbose: bool | None = None) -> Iterator[None]:
    """The boundary as a ``with`` block: every OSError, and the exception
    types in ``catch``, become one line; ``path`` is the place being written."""
    kinds = (*catch, OSError)
    try:
        yield
    except typer.Exit:
        raise
    except kinds as exc:
        report_error(exc, verbose=verbose, code=code, path=path)


def guarded(verbose: bool, fn: Callable[[], T], code: int = USAGE) -> T:
    """Run ``fn``; turn user-facing errors into one line (traceback with -v)."""
    with guard(*USER_ERRORS, code=code, verbose=verbose):
        return fn()
    raise AssertionError("unreachable")  # guard either returned or exited


def last_resort(exc: BaseException) -> int | None:
    """For ``main``: the exit code after reporting a user error (USER_ERRORS)
    that escaped a command in one line, or None for anything else (a bug: let
    it show)."""
    if not isinstance(exc, USER_ERRORS):
        return None
    if verbose_requested():
        traceback.print_exception(exc)
    typer.echo(f"error: {message_of(exc)}", err=True)
    return USAGE


def _usage_error_type() -> type[Exception]:
    # typer 0.2x carries its own copy of click; older releases use click itself
    try:
        from typer._click.exceptions import UsageError
    except ImportError:
        from click.exceptions import UsageError
    return UsageError


@contextlib.contextmanager
def one_line_usage() -> Iterator[None]:
    """A usage error (an option value that does not parse or is out of its
    range, a missing option, an unknown command) as one line naming the
    command and the option, where typer would draw a usage box."""
    try:
        yield
    except _usage_error_type() as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare command: its help, as typer shows it
            raise
        ctx = getattr(exc, "ctx", None)
        names = []
        while ctx is not None and ctx.parent is not None:  # the root's name is the program's
            names.insert(0, ctx.info_name or "")
            ctx = ctx.parent
        param = getattr(exc, "param", None)
        opts = [o for o in getattr(param, "opts", None) or [] if o.startswith("--")]
        bad_value = bool(opts and getattr(exc, "message", None))
        # a bad value is named as a bad params value is (--iterations: ...)
        text = f"{opts[0]}: {exc.message}" if bad_value else exc.format_message()
        text = " ".join(text.split())  # typer wraps long messages
        where = " ".join(n for n in names if n)
        fail(text if bad_value or not where else f"{where}: {text}")


class OneLineUsageGroup(TyperGroup):
    """The app's group: every usage error below it is one line (see
    :func:`one_line_usage`). Parsing is left to typer (standalone mode, so
    ``typer.Exit`` codes still reach the shell)."""

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        with one_line_usage():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx: Any) -> Any:
        with one_line_usage():  # a subcommand's options are parsed inside its group's invoke
            return super().invoke(ctx)
