"""Finding stage types: the modules registered in the ``fpgs_flow.stages``
entry-point group (the project's own ``stages`` package among them), plus
the plugin modules a pipeline names.

An entry point names a module; when that module is a package, every module
in it is imported too, so a package of stage modules is registered once.
Importing a module registers its stage types (``@stage``) and plan-time
partition dimensions (``@dimension``)."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from collections.abc import Mapping, Sequence
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType

from .stage import StageType, registry

ENTRY_POINT_GROUP = "fpgs_flow.stages"

_loaded: set[str] = set()  # entry-point modules imported in this process


def _import_tree(name: str) -> ModuleType:
    module = importlib.import_module(name)
    if hasattr(module, "__path__"):  # a package: its modules too
        for sub in pkgutil.iter_modules(module.__path__):
            importlib.import_module(f"{module.__name__}.{sub.name}")
    return module


def load_entry_points(group: str = ENTRY_POINT_GROUP) -> list[str]:
    """Import the modules registered under ``group``; returns their names."""
    names = sorted({ep.value.split(":")[0].strip() for ep in entry_points(group=group)})
    for name in names:
        if name not in _loaded:
            _import_tree(name)
            _loaded.add(name)
    return names


def load_stage_types(plugins: Sequence[str] = (), base: Path | None = None) -> Mapping[str, StageType]:
    """Import the stage modules of the entry-point group and ``plugins``
    (module names, importable from ``base``); return the registry."""
    load_entry_points()
    if base is not None and plugins and str(base) not in sys.path:
        sys.path.insert(0, str(base))
    for name in plugins:
        if not name or name.startswith("."):  # import_module's ValueError / TypeError: say what is wrong
            raise ImportError(f"{name!r} is not an absolute module name")
        try:
            importlib.import_module(name)
        except (ImportError, SyntaxError):
            raise
        except Exception as exc:  # the plugin's own code failed as it was imported: its error, in one line
            raise ImportError(f"{name}: {type(exc).__name__}: {exc} (raised while importing it)") from exc
    return registry()
