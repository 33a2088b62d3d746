"""Artifact kinds: what a stage output is, and how a consumer loads it.

A stage type declares the kind of each output (``outputs={"store":
"gaussians", "metrics.json": "json"}``) and the kind each input expects.
The engine knows kinds only by name: the library side registers a handler
per kind (the project's in ``stages/_kinds.py``) whose ``load(path)`` turns
an output's path into a typed object or handle (a Gaussian store, a style
dictionary, a dict for JSON) and whose optional ``describe(path)`` says in
one line what is there, and whose optional ``save(path, value, **options)``
writes a value as an output of the kind (``ctx.save(name, value)``).
``file`` and ``folder`` are the untyped kinds: their
``load`` returns the path, and they are what a plugin's list of output
names gets. Kinds are not part of any cache key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

#: the kinds that say nothing about an output's content (load gives the path)
UNTYPED = ("file", "folder")


@runtime_checkable
class ArtifactKind(Protocol):
    """An IO handler of one kind of artifact. ``load`` may raise the library's
    own errors (FileNotFoundError, UserInputError...) for a bad artifact; a
    handler may also define ``describe(path) -> str``, ``save(path, value,
    **options)`` (what ``ctx.save`` calls), and ``load_in(path,
    ctx)``, which a stage's ``ctx.load`` calls instead of ``load`` when the
    object depends on the task's context (the manifest's dataset root)."""

    #: what the kind is, for messages and the docs ("a Gaussian store")
    what: str

    def load(self, path: Path) -> Any: ...


@dataclass(frozen=True)
class PathKind:
    """An untyped output: loading it gives its path."""

    what: str

    def load(self, path: Path) -> Path:
        return Path(path)


_KINDS: dict[str, ArtifactKind] = {"file": PathKind("a file"), "folder": PathKind("a folder")}


def register_kind(name: str, handler: ArtifactKind) -> ArtifactKind:
    """Register (or replace, on a module's re-import) the handler of a kind."""
    if not isinstance(handler, ArtifactKind):
        raise TypeError(f"artifact kind {name!r}: the handler needs a 'what' and a load(path)")
    _KINDS[name] = handler
    return handler


def artifact_kinds() -> Mapping[str, ArtifactKind]:
    return _KINDS


def get_kind(name: str) -> ArtifactKind:
    try:
        return _KINDS[name]
    except KeyError:
        raise KeyError(f"unknown artifact kind {name!r}; registered: {', '.join(sorted(_KINDS))}") from None


def untyped_kind(output: str) -> str:
    """The kind of an output declared by name only: a name with a suffix is a file."""
    return "file" if Path(output).suffix else "folder"


def outputs_meant(outputs: Mapping[str, str], kind: str) -> list[str] | None:
    """The outputs of ``kind`` that a reference to a whole artifact with these
    ``outputs`` (name -> kind) may mean; it is valid when there is exactly one.
    None when there is none but some output is untyped: the reference then
    means the artifact's folder as it is. (The load-time check and the stage's
    resolution of the path both follow this rule.)"""
    found = [o for o, k in outputs.items() if k == kind]
    if not found and any(k in UNTYPED for k in outputs.values()):
        return None
    return found


def kind_mismatch(expected: str | None, actual: str) -> bool:
    """Whether an output of kind ``actual`` cannot feed an input expecting
    ``expected``; an untyped output or input matches anything."""
    return expected is not None and expected not in UNTYPED and actual not in UNTYPED and actual != expected
