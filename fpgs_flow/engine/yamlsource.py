"""YAML files read safely, with the line of every value.

Duplicate keys, alias bombs and non-UTF-8 text are one-line errors naming
the file and the line; :func:`located_error` formats the errors of the
schema checks that follow the same way."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from fpgs_flow.errors import UserInputError


class PipelineError(UserInputError):
    """A pipeline.yaml problem; the message is one line naming file, line and field."""


# ---------------------------------------------------------------------------
# YAML with source positions

#: Nodes a document may expand to through its aliases: a tiny "billion
#: laughs" file would otherwise expand to billions in pydantic's validation.
#: A bigger document is refused only when aliases make most of it (it expands
#: to more than ALIAS_GROWTH times the nodes written out), so that a long but
#: honest file loads: its expansion stays linear in its size.
MAX_EXPANDED_NODES = 100_000
ALIAS_GROWTH = 2

_MERGE_TAG = "tag:yaml.org,2002:merge"


class YAMLSourceError(PipelineError):
    """A YAML file that cannot be read safely; ``line`` is 1-based or None and
    ``detail`` is the message without the file and line (for callers that
    format positions their own way)."""

    def __init__(self, path: Path, line: int | None, detail: str) -> None:
        self.path, self.line, self.detail = path, line, detail
        super().__init__(f"{path}:{line}: {detail}" if line else f"{path}: {detail}")


def read_utf8(path: Path) -> str:
    """The text of ``path``; a file that is not UTF-8 is a one-line error naming it."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise YAMLSourceError(path, None, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})") from None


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
        # len(sizes): the distinct nodes written out so far (each walked once)
        if size > MAX_EXPANDED_NODES and size > ALIAS_GROWTH * len(sizes):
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
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        lines = _map_lines(path, node)  # before constructing: refuse bombs and duplicates first
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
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
            out += ("." if out else "") + str(part)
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
