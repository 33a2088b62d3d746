"""The worked examples of the docs, which the guide tests run as written."""

from __future__ import annotations

import re
from pathlib import Path


def example_in(doc: Path, name: str) -> str:
    """The code block that follows ``<!-- example: NAME -->`` in ``doc``."""
    m = re.search(rf"<!-- example: {re.escape(name)} -->\n```\w+\n(.*?)\n```", doc.read_text(), re.S)
    assert m, f"docs/{doc.name} has no example {name}"
    return m.group(1) + "\n"
