"""Finding stage types: every module of the ``stages`` package, plus the
plugin modules a pipeline names."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from .stage import StageType, registry


def load_stage_types(plugins: Sequence[str] = (), base: Path | None = None) -> Mapping[str, StageType]:
    """Import the built-in stage modules and ``plugins`` (module names,
    importable from ``base``); return the registry."""
    import stages as builtin

    for mod in pkgutil.iter_modules(builtin.__path__):
        importlib.import_module(f"{builtin.__name__}.{mod.name}")
    if base is not None and plugins and str(base) not in sys.path:
        sys.path.insert(0, str(base))
    for name in plugins:
        importlib.import_module(name)
    return registry()
