"""A test plugin that fails chosen tasks on purpose (failure isolation and
resume drills).

Named in a pipeline's ``plugins:``, it fails every task whose id or stage
name is in ``FPGS_FLOW_FAIL`` (comma-separated, e.g.
``reconstruct[block=b002]`` or ``merge``), read on the worker when the task
starts; a cached task is not run, so it does not fail. The engine has no
such switch: it only offers the ``before_task`` hook this registers.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from fpgs_flow.engine.hooks import before_task
from fpgs_flow.engine.stage import StageError
from fpgs_flow.engine.task import TaskSpec

FAIL_ENV = "FPGS_FLOW_FAIL"
MODULE = Path(__file__).stem


@before_task
def fail_on_purpose(spec: TaskSpec) -> None:
    chosen = {s.strip() for s in os.environ.get(FAIL_ENV, "").split(",") if s.strip()}
    if spec.task_id in chosen or spec.stage in chosen:
        raise StageError(f"injected failure in {spec.task_id} ({FAIL_ENV})")


def with_fault_injection(pipeline: Path) -> Path:
    """Add this plugin to the ``plugins:`` of the pipeline file ``pipeline``
    and copy it beside the file (so a CLI subprocess and dask workers import
    it from the pipeline's folder too); returns ``pipeline``."""
    shutil.copy(__file__, pipeline.parent / f"{MODULE}.py")
    text = pipeline.read_text()
    listed = re.search(r"^plugins: \[(.*)\]$", text, flags=re.M)
    if listed is None:
        text = f"plugins: [{MODULE}]\n{text}"
    elif MODULE not in listed.group(1).split(", "):
        names = [n for n in listed.group(1).split(", ") if n] + [MODULE]
        text = text[: listed.start()] + f"plugins: [{', '.join(names)}]" + text[listed.end():]
    pipeline.write_text(text)
    return pipeline
