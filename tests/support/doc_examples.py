"""The worked examples of the docs, which the guide tests run as written."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

DOCS = Path(__file__).resolve().parents[2] / "docs"


def example_in(doc: Path, name: str) -> str:
    """The code block that follows ``<!-- example: NAME -->`` in ``doc``."""
    m = re.search(rf"<!-- example: {re.escape(name)} -->\n```\w+\n(.*?)\n```", doc.read_text(), re.S)
    assert m, f"docs/{doc.name} has no example {name}"
    return m.group(1) + "\n"


def examples_of(page: str) -> Callable[[str], str]:
    """``example_in`` for one page of docs/ (``page``: its file name)."""
    return lambda name: example_in(DOCS / page, name)
