"""What the client hands a worker for one task: a :class:`~.task.TaskSpec`
built from the plan (paths as strings, the upstream outputs' kinds, the
store and the shipped files of an object-store workspace)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .pipeline_model import Pipeline, ResolvedStage
from .plan import Task, task_dataset
from .task import TaskSpec


def _read_beside(s: ResolvedStage, t: Task, dataset: Any) -> tuple[str, ...]:
    """The files a task reads that its spec does not name: those beside its
    partition files (a reference's label map) and its external inputs (the
    paths its key hashes)."""
    out = []
    if s.type.companions is not None:
        out += [str(c) for group in t.partition_files.values() for f in group for c in s.type.companions(Path(f))]
    if s.type.external_inputs is not None:
        got = s.type.external_inputs(s.params, dataset, t.partition)
        if not isinstance(got, Mapping):  # a mapping names files by name (weights): each worker has its own
            out += [str(q) for q in got]
    return tuple(out)


def task_spec(p: Pipeline, s: ResolvedStage, t: Task, opts: Any, *, fence: str | None, shipper: Any = None) -> TaskSpec:
    """``opts``: the run's RunOptions; ``shipper``: an object-store
    workspace's :class:`~.shipping.Shipper` (None on a disk)."""
    dataset = task_dataset(p, s, t.partition)
    files = {k: [str(x) for x in v] for k, v in t.partition_files.items()}
    return TaskSpec(
        task_id=t.id, stage=t.stage, stage_type=s.type.name, plugins=list(p.plugins),
        base=str(p.path.parent), params=s.params.model_dump(mode="python"), partition=t.partition,
        inputs={k: ({lk: str(lv) for lk, lv in v.items()} if isinstance(v, dict) else str(v)) for k, v in t.inputs.items()},
        key=t.key, identity=t.identity, artifact_dir=str(t.artifact_dir), outputs=list(s.type.outputs),
        dataset=dataset, partition_files=files,
        num_threads=opts.threads, share_threads=opts.share_threads, force=t.stage in opts.force,
        fence=fence,
        storage=None if p.remote is None else {"url": p.remote.url, "options": p.remote.options},
        # every task gets the dataset's folder: one that does not read the dataset itself still reads
        # files an upstream artifact recorded in it (a manifest's images, as ``project:`` paths)
        shipped=None if shipper is None else shipper.ship(
            dataset if dataset is not None else {"root": (p.dataset or {}).get("root")}, files,
            companions=_read_beside(s, t, dataset)),
        sources={k: {"ref": str(r), "output": r.output, "outputs": dict(p.stage(r.stage).type.output_kinds),
                     "optional": list(p.stage(r.stage).type.optional_outputs)}
                 for k, r in s.inputs.items()},
    )
