"""The built-in kinds that a library class loads name it by module and
attribute (imported at the first load); a misspelt one would fail only when
a consumer first loads that kind, so every name is resolved here."""

import importlib

from stages._kinds import KINDS


def test_every_lazy_kind_reader_names_a_callable():
    named = {name: kind.reader.args for name, kind in KINDS.items() if hasattr(getattr(kind, "reader", None), "args")}
    assert {"features", "boxes", "segments", "views"} <= set(named)
    for name, (module, cls, method) in named.items():
        assert callable(getattr(getattr(importlib.import_module(module), cls), method)), name
