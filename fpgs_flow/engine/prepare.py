"""Loading a pipeline whose dataset must be made first.

:func:`~.config.load_pipeline` writes nothing: a dataset loader that finds
its data missing raises :class:`~.partitions.DatasetNotReady` with the
pipeline that makes it (for the built-in stages, a synthetic manifest's
``synth`` / ``synth_surfels`` stages). :func:`load_prepared`, used by the
commands that write (run, resume, batch-stylize), writes that pipeline, runs
it like any other (cached, recorded, in its own workspace) and loads again.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from .config import load_pipeline
from .pipeline_model import Pipeline
from .partitions import DatasetNotReady
from .yamlsource import PipelineError

#: recipes a dataset may chain (one makes the data, the next what is made from it)
_MAX_ROUNDS = 3


def load_prepared(path: str | Path, overrides: Mapping[str, Any] | None = None, *, reporter: Any = None,
                  workspace: str | None = None) -> Pipeline:
    """:func:`~.config.load_pipeline`, first running the pipeline that makes
    its dataset where one is needed; a failure of that run is one line."""
    from .execute import run_pipeline  # late: execute imports the config side

    for _ in range(_MAX_ROUNDS):
        try:
            return load_pipeline(path, overrides, workspace)
        except DatasetNotReady as exc:
            recipe = write_recipe(exc.recipe_path, exc.recipe, exc.comment)
            res = run_pipeline(load_pipeline(recipe), reporter=reporter)
            if not res.ok:
                first = next(iter(res.errors.values()), "") or "not finished"
                raise PipelineError(f"{recipe}: making the dataset failed: {first.splitlines()[0]}") from None
    return load_pipeline(path, overrides, workspace)


def write_recipe(path: Path, recipe: Mapping[str, Any], header: str = "") -> Path:
    """Write a dataset's recipe pipeline (only when it changed, atomically)."""
    text = header + yaml.safe_dump(dict(recipe), sort_keys=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.is_file() or path.read_text() != text:
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path
