"""YAML files read safely, with the line of every value.

Duplicate keys, alias bombs, non-UTF-8 text and files past the bounds below
(size, values, nesting, the length of one value) are one-line errors naming
the file and the line; :func:`located_error` formats the errors of the
schema checks that follow the same way.

Plain scalars resolve as in YAML 1.2's core schema, not PyYAML's YAML 1.1:
``1:30`` (sexagesimal 90), ``010`` (octal 8), ``yes``/``no``/``on``/``off``
(booleans), ``2024-01-01`` (a date) and ``=`` stay strings, so a typo is
refused by the schema instead of silently becoming another number; a
boolean is ``true`` or ``false``."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.resolver import BaseResolver
from pydantic import ValidationError

from fpgs_flow.errors import UserInputError


class PipelineError(UserInputError):
    """A pipeline.yaml problem; the message is one line naming file, line and field."""


# ---------------------------------------------------------------------------
# YAML with source positions

#: Nodes a document may expand to through its aliases: a tiny "billion
#: laughs" file would otherwise expand to billions in pydantic's validation.
MAX_EXPANDED_NODES = 100_000

#: Bounds on any file read here, each checked while it is read so that a
#: hostile file is refused in a fraction of a second: the largest pipeline
#: of the project is 10 KB of about 600 values, 6 levels deep.
MAX_FILE_BYTES = 1 << 20  # bytes of the file (1 MiB)
MAX_NODES = 20_000  # values, lists and mappings written out (about 0.2 s to read)
MAX_DEPTH = 64  # lists and mappings nested in each other
MAX_SCALAR_CHARS = 10_000  # characters of one key or value
#: characters a value may not hold (YAML's escapes can write them): C0 and C1
#: controls but tab, newline and carriage return; NUL would reach the OS as a path
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]")
#: how much of a long user value an error line quotes
SHOWN_CHARS = 80

_MERGE_TAG = "tag:yaml.org,2002:merge"


class YAMLSourceError(PipelineError):
    """A YAML file that cannot be read safely; ``line`` is 1-based or None and
    ``detail`` is the message without the file and line (for callers that
    format positions their own way)."""

    def __init__(self, path: Path, line: int | None, detail: str) -> None:
        self.path, self.line, self.detail = path, line, detail
        super().__init__(f"{path}:{line}: {detail}" if line else f"{path}: {detail}")


def shown(value: object, limit: int = SHOWN_CHARS) -> str:
    """``repr(value)`` for an error line, cut after ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def read_utf8(path: Path) -> str:
    """The text of ``path``; a file that is not UTF-8 or is larger than
    MAX_FILE_BYTES is a one-line error naming it."""
    with open(path, "rb") as f:  # at most one byte past the bound: a device or FIFO never ends
        raw = f.read(MAX_FILE_BYTES + 1)
    if len(raw) > MAX_FILE_BYTES:
        try:
            size = path.stat().st_size
        except OSError:
            size = 0
        what = f"{size:,} bytes" if size > MAX_FILE_BYTES else f"more than {MAX_FILE_BYTES:,} bytes"  # a device, a FIFO
        raise YAMLSourceError(path, None, f"{what}: a pipeline or manifest may be at most {MAX_FILE_BYTES:,} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise YAMLSourceError(path, None, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})") from None


class _Core12Resolver(BaseResolver):
    """PyYAML's implicit types less YAML 1.1's surprises (see the module doc)."""


for _tag, _pattern, _first in (
    ("bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    ("float", r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+][0-9]+)?
                 |\.[0-9][0-9_]*(?:[eE][-+][0-9]+)?
                 |[-+]?\.(?:inf|Inf|INF)
                 |\.(?:nan|NaN|NAN))$""", "-+0123456789."),
    ("int", r"^(?:[-+]?0b[01_]+|[-+]?(?:0|[1-9][0-9_]*)|[-+]?0x[0-9a-fA-F_]+)$", "-+0123456789"),
    ("merge", r"^(?:<<)$", "<"),
    ("null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
):
    _Core12Resolver.add_implicit_resolver(f"tag:yaml.org,2002:{_tag}", re.compile(_pattern, re.X), list(_first))

#: libyaml's parser when PyYAML has it (scanning a 1 MB file in C, not Python);
#: the composer stays PyYAML's Python one, whose recursion ends in a
#: RecursionError where libyaml's would overflow the C stack
try:
    from yaml.cyaml import CParser

    _PARSER: tuple[type, ...] = (CParser,)
except ImportError:  # PyYAML built without libyaml
    _PARSER = (yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser)


class _BoundedLoader(Composer, *_PARSER, SafeConstructor, _Core12Resolver):  # type: ignore[misc]
    """A safe loader that refuses, as it composes, more than MAX_NODES
    values, nesting deeper than MAX_DEPTH, a key or value longer than
    MAX_SCALAR_CHARS characters and control characters in a value."""

    def __init__(self, text: str, path: Path) -> None:
        if _PARSER[0] is yaml.reader.Reader:
            yaml.reader.Reader.__init__(self, text)
            yaml.scanner.Scanner.__init__(self)
            yaml.parser.Parser.__init__(self)
        else:
            _PARSER[0].__init__(self, text)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        _Core12Resolver.__init__(self)
        self._path, self._nodes = path, 0
        self._loc: list[Any] = []  # the YAML path being composed (None: a key)

    def _refuse(self, detail: str) -> YAMLSourceError:
        where = _fmt_loc(tuple(p for p in self._loc if p is not None))
        return YAMLSourceError(self._path, self.peek_event().start_mark.line + 1, f"{where}: {detail}")

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        # index: a mapping value's key node, a list item's position, None for a key
        self._loc.append(index.value if isinstance(index, yaml.Node) else index)
        self._nodes += 1
        try:
            if self._nodes > MAX_NODES:
                raise self._refuse(f"more than {MAX_NODES:,} values; a pipeline or manifest is not a data file")
            if len(self._loc) > MAX_DEPTH:
                raise self._refuse(f"invalid YAML: nested too deeply (more than {MAX_DEPTH} levels)")
            return super().compose_node(parent, index)
        finally:
            self._loc.pop()

    def compose_scalar_node(self, anchor: str | None) -> yaml.ScalarNode:
        value = self.peek_event().value
        if len(value) > MAX_SCALAR_CHARS:
            raise self._refuse(f"a value of {len(value):,} characters ({shown(value)}); at most {MAX_SCALAR_CHARS:,}")
        bad = _CONTROL.search(value)
        if bad:
            raise self._refuse(f"{shown(value)} holds the control character U+{ord(bad.group()):04X}")
        return super().compose_scalar_node(anchor)


def _map_lines(path: Path, root: yaml.Node | None) -> dict[tuple, int]:
    """Map every YAML path to its line, refusing duplicate keys and huge alias
    expansions (see MAX_EXPANDED_NODES). Linear in the file: an alias is the
    node it names (the composer shares it), so a node seen before is neither
    walked nor counted again; its expanded size is memoised by identity."""
    lines: dict[tuple, int] = {}
    sizes: dict[int, int] = {}  # id(node) -> expanded size

    def walk(n: yaml.Node, loc: tuple, line: int) -> int:
        if id(n) in sizes:  # an alias: its line once, its size from the memo
            lines.setdefault(loc, line)
            return sizes[id(n)]
        sizes[id(n)] = 1  # provisional: a recursive alias must not loop
        lines[loc] = line
        size = 1
        if isinstance(n, yaml.MappingNode):
            seen: set[tuple[str, Any]] = set()
            for k, v in n.value:
                key = k.value
                ident = (k.tag, key if isinstance(key, str) else id(k))
                if ident in seen and k.tag != _MERGE_TAG:
                    raise YAMLSourceError(path, k.start_mark.line + 1, f"{_fmt_loc(loc)}: duplicate key {key!r}")
                seen.add(ident)
                # the field's line is its key's (errors point at the key)
                size += walk(v, loc + (key,), k.start_mark.line + 1)
        elif isinstance(n, yaml.SequenceNode):
            for i, v in enumerate(n.value):
                # an alias item's own mark is its anchor's: the list's line is nearer
                size += walk(v, loc + (i,), line if id(v) in sizes else v.start_mark.line + 1)
        # (at most MAX_NODES are written out: more than this is made by aliases)
        if size > MAX_EXPANDED_NODES:
            raise YAMLSourceError(
                path, line, f"{_fmt_loc(loc)}: aliases expand to more than {MAX_EXPANDED_NODES:,} values; write the data out or reuse less",
            )
        sizes[id(n)] = size
        return size

    if root is not None:
        walk(root, (), root.start_mark.line + 1)
    return lines


def load_yaml_with_lines(path: Path) -> tuple[Any, dict[tuple, int]]:
    """Safe-load a YAML file and map every YAML path (tuple of keys/indices)
    to its 1-based line number. Raises :class:`YAMLSourceError`."""
    text = read_utf8(path)
    loader = _BoundedLoader(text, path)
    try:
        node = loader.get_single_node()
        lines = _map_lines(path, node)  # before constructing: refuse bombs and duplicates first
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        if "nesting depth" in problem:  # PyYAML >= 6.0.5 bounds nesting itself, before our own check
            problem = f"nested too deeply (more than {MAX_DEPTH} levels)"
        raise YAMLSourceError(path, mark.line + 1 if mark is not None else None, f"invalid YAML: {problem}") from None
    except RecursionError:
        raise YAMLSourceError(path, None, "invalid YAML: nested too deeply") from None
    except ValueError as exc:  # PipelineError, or a constructor's (e.g. an integer of 5,000 digits)
        if isinstance(exc, PipelineError):
            raise
        raise YAMLSourceError(path, None, f"invalid YAML: {str(exc).splitlines()[0]}") from None
    finally:
        loader.dispose()
    return data, lines


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            text = str(part)  # a user's key: quoted when long or not printable (a newline)
            out += ("." if out else "") + (text if text.isprintable() and len(text) <= SHOWN_CHARS else shown(text))
    return out or "<top>"


def _line_for(lines: Mapping[tuple, int], loc: tuple) -> int | None:
    loc = tuple(loc)
    while loc:
        if loc in lines:
            return lines[loc]
        loc = loc[:-1]
    return lines.get(())


def located_error(path: Path, lines: Mapping[tuple, int], loc: tuple, message: str) -> PipelineError:
    line = _line_for(lines, loc)
    where = f"{path}:{line}" if line else str(path)
    return PipelineError(f"{where}: {_fmt_loc(loc)}: {message}")


def pydantic_error(path: Path, lines: Mapping[tuple, int], exc: ValidationError, prefix: tuple = ()) -> PipelineError:
    # a misspelt key usually also makes a required one missing: name the typo
    errors = sorted(exc.errors(), key=lambda e: (e["type"] != "extra_forbidden", _line_for(lines, prefix + tuple(e["loc"])) or 0))
    err = errors[0]
    loc = prefix + tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    extra = len(exc.errors()) - 1
    suffix = f" (and {extra} more error{'s' if extra > 1 else ''})" if extra else ""
    return located_error(path, lines, loc, msg + suffix)
