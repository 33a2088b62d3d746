"""Entry-point plugin groups, shared by the registries of dataset readers and
render backends: a group's modules are imported once per process, and one
that fails to import is remembered and named when something it would have
registered is asked for, so one broken package takes neither the other
plugins nor the CLI down with it."""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points


class PluginGroup:
    """The modules named by one entry-point group (``name = module[:attr]``)."""

    def __init__(self, group: str) -> None:
        self.group = group
        self.failed: dict[str, str] = {}  # "name = value" -> the import's first error line
        self.loaded = False

    def load(self) -> None:
        """Import every module of the group, once (a plugin that looks the
        registry up while it imports sees what is registered so far)."""
        if self.loaded:
            return
        self.loaded = True
        for ep in sorted(entry_points(group=self.group), key=lambda e: e.name):
            try:
                importlib.import_module(ep.value.split(":")[0].strip())
            except Exception as e:  # a plugin's own bug or missing dependency
                self.failed[f"{ep.name} = {ep.value}"] = f"{type(e).__name__}: {e}".splitlines()[0]

    def failures(self) -> str:
        """What to add to an 'unknown name' error: the plugins that did not import."""
        return "".join(f"; the {self.group} entry point {ep} failed to import ({why})" for ep, why in self.failed.items())
