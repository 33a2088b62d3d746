"""Expanding a pipeline into tasks (one per stage partition) with cache keys.

A task's key hashes the stage type and version, the canonical params, the
partition, the keys of the upstream artifacts it reads, and content digests
of the external files it declares (dataset files, style images). Partitions
published by a stage (the blocks of a partitioner) are known only once that
stage's artifacts exist, so stages are expanded incrementally: the executor
calls :meth:`Planner.expand` whenever what a stage needs is known.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpgs_flow.recorded_paths import relative_path

from .artifacts import ArtifactStore, partition_label
from .remote_artifacts import RemoteArtifactStore
from .pipeline_model import Pipeline, ResolvedStage, publisher_of
from .hashing import FingerprintCache, hash_obj
from .integrity import artifact_problem
from .partitions import dataset_for_partition

#: The recorded facts of an artifact's ``_meta.json`` that a stage declared
#: with ``reads_upstream_meta`` gets of each upstream task (and is keyed by).
UPSTREAM_FACTS = ("seconds", "started", "finished", "host", "record")
#: facts only newer artifacts record (engine/memory.py), handed on when
#: present: a downstream key of an artifact built before keeps its value
OPTIONAL_UPSTREAM_FACTS = ("memory",)

#: prefix of an external input keyed by the name its stage gave it (a
#: weights file found through FPGS_FLOW_WEIGHTS), not by its place
NAMED_EXTERNAL = "@"


def task_dataset(p: Pipeline, s: ResolvedStage, partition: Mapping[str, str]) -> dict[str, Any] | None:
    """The dataset manifest a task of ``s`` is handed: none for a stage that
    does not read it, else the manifest as its partition sees it."""
    return dataset_for_partition(p.dataset, partition) if s.type.reads_dataset else None


@dataclass
class Task:
    stage: str
    partition: dict[str, str]
    label: str
    key: str
    identity: dict[str, Any]
    inputs: dict[str, Path | dict[str, Path]]
    deps: list[str]  # ids of upstream tasks
    artifact_dir: Path
    partition_files: dict[str, list[Path]] = field(default_factory=dict)
    cached_meta: dict[str, Any] | None = None
    reason: str = ""

    @property
    def id(self) -> str:
        return f"{self.stage}[{self.label}]"

    @property
    def cached(self) -> bool:
        return self.cached_meta is not None


class Planner:
    """``read_only``: never write into the workspace (plan, status, verify).
    ``verify``: a cached artifact whose files no longer match the digests in
    its metadata is moved aside and planned again (resume)."""

    def __init__(self, pipeline: Pipeline, force: set[str] | None = None, *, read_only: bool = False, verify: bool = False):
        if read_only and verify:
            raise ValueError("a read-only planner cannot set corrupt artifacts aside")
        self.p = pipeline
        self.store: ArtifactStore | RemoteArtifactStore = (
            RemoteArtifactStore(pipeline.remote) if pipeline.remote is not None else ArtifactStore(pipeline.workspace))
        self.fingerprints = FingerprintCache(pipeline.workspace / "cache" / "fingerprints.json", persist=not read_only)
        self.force = set(force or ())
        self.verify = verify
        self.read_only = read_only
        self.tasks: dict[str, list[Task]] = {}  # stage -> tasks, once expanded
        self.published: dict[str, dict[str, list[str]]] = {}  # task id -> published dims

    # -- partition values ---------------------------------------------------

    def _dim_values(self, s: ResolvedStage, dim: str) -> list[str] | None:
        if dim in self.p.partition_values:  # supplied at plan time
            return list(self.p.partition_values[dim])
        pub = publisher_of(self.p, s.name, dim)
        assert pub is not None  # checked when the pipeline was loaded
        tasks = self.tasks.get(pub)
        if tasks is None:
            return None
        if dim in self.p.stage(pub).dims:
            return sorted({t.partition[dim] for t in tasks})
        values: set[str] = set()
        for t in tasks:
            pubd = self.published.get(t.id)
            if pubd is None:
                return None  # the publisher has not finished yet
            values.update(pubd.get(dim, []))
        return sorted(values)

    def _published_for(self, s: ResolvedStage, partition: dict[str, str]) -> bool:
        """Whether every published value of ``partition`` was published by a
        task of the same partition of the dimensions the publisher shares
        with ``s``: the segments of one sequence are not the other's."""
        for d, v in partition.items():
            if d in self.p.partition_values:
                continue
            pub = publisher_of(self.p, s.name, d)
            if pub is None or d in self.p.stage(pub).dims:
                continue
            shared = [x for x in self.p.stage(pub).dims if x in partition]
            if not shared:
                continue
            if not any(v in self.published.get(t.id, {}).get(d, []) for t in self.tasks.get(pub, [])
                       if all(t.partition[x] == partition[x] for x in shared)):
                return False
        return True

    def waiting_on(self, s: ResolvedStage) -> list[str]:
        """Stages whose completion this stage's expansion waits for."""
        out = [r.stage for r in s.inputs.values() if r.stage not in self.tasks]
        for d in s.dims:
            if d not in self.p.partition_values:
                pub = publisher_of(self.p, s.name, d)
                if pub in self.tasks and self._dim_values(s, d) is None:
                    out.append(pub)
        if s.type.reads_upstream_meta and not self.read_only:
            # its key holds its upstream tasks' facts: known once they have
            # finished (a read-only plan keys it by the facts there are now)
            out += [r.stage for r in s.inputs.values()
                    if r.stage in self.tasks and any(t.id not in self.published for t in self.tasks[r.stage])]
        return list(dict.fromkeys(out))

    def can_expand(self, s: ResolvedStage) -> bool:
        return s.name not in self.tasks and not self.waiting_on(s)

    # -- keys ---------------------------------------------------------------

    def _external(self, s: ResolvedStage, partition: dict[str, str], files: dict[str, list[Path]]) -> dict[str, str]:
        paths: list[Path] = []
        named: dict[str, Path | None] = {}
        if s.type.external_inputs is not None:
            got = s.type.external_inputs(s.params, task_dataset(self.p, s, partition), partition)
            if isinstance(got, Mapping):  # files outside the project (weights): keyed by name, not place
                named = dict(got)
            else:
                paths.extend(got)
        for group in files.values():
            paths.extend(group)
            if s.type.companions is not None:  # read from beside them (a reference's label map)
                paths.extend(c for f in group for c in s.type.companions(Path(f)))
        # named relative to the pipeline's folder: a project moved or copied
        # elsewhere keeps its keys (the content digest is what matters)
        base = self.p.path.parent
        out = {relative_path(q, base): self.fingerprints.digest(Path(q)) for q in paths}
        for name, q in sorted(named.items()):
            out[NAMED_EXTERNAL + name] = "missing" if q is None else self.fingerprints.digest(Path(q))
        return out

    def expand(self, s: ResolvedStage) -> list[Task]:
        dims = s.dims
        value_lists = []
        for d in dims:
            vals = self._dim_values(s, d)
            assert vals is not None
            value_lists.append(vals)
        tasks: list[Task] = []
        for combo in itertools.product(*value_lists) if dims else [()]:
            partition = dict(zip(dims, combo))
            if not self._published_for(s, partition):
                continue
            label = partition_label(partition)
            files: dict[str, list[Path]] = {}
            for d, v in partition.items():
                if d in self.p.partition_values:
                    files[d] = list(self.p.partition_values[d][v])
            inputs: dict[str, Path | dict[str, Path]] = {}
            upstream: dict[str, Any] = {}
            deps: list[str] = []
            for in_name, ref in sorted(s.inputs.items()):
                up_stage = self.p.stage(ref.stage)
                shared = set(up_stage.dims) & set(dims)
                matches = [t for t in self.tasks[ref.stage] if all(t.partition[d] == partition[d] for d in shared)]
                deps.extend(t.id for t in matches)

                def out_path(t: Task) -> Path:
                    return t.artifact_dir / ref.output if ref.output else t.artifact_dir

                if set(up_stage.dims) <= set(dims):
                    if len(matches) != 1:
                        raise RuntimeError(f"{s.name}[{label}]: expected one partition of {ref.stage}, found {len(matches)}")
                    inputs[in_name] = out_path(matches[0])
                    upstream[in_name] = {"ref": str(ref), "key": matches[0].key}
                else:
                    inputs[in_name] = {t.label: out_path(t) for t in matches}
                    upstream[in_name] = {"ref": str(ref), "keys": {t.label: t.key for t in matches}}
            identity = {
                "stage_type": s.type.name,
                "version": s.type.version,
                "params": s.params.model_dump(mode="json"),
                "partition": partition,
                "upstream": upstream,
                "external": self._external(s, partition, files),
            }
            # where the dataset's files live is not part of a key (their content is, via
            # the stages' external inputs), so a moved project keeps its cache; a task
            # partitioned by sequence is keyed by its own sequence's entry only
            if s.type.reads_dataset:
                identity["dataset"] = hash_obj(dataset_for_partition(self.p.dataset_keyed, partition))
            if s.type.reads_upstream_meta:  # only then: other stages' keys stay as they were
                identity["upstream_meta"] = self._upstream_facts(deps)
            if s.type.reads_pipeline_file:  # a name, not a path: a moved project keeps its keys
                identity["pipeline_file"] = self.p.path.name
            key = hash_obj(identity)[:32]
            task = Task(
                stage=s.name, partition=partition, label=label, key=key, identity=identity,
                inputs=inputs, deps=sorted(set(deps)), artifact_dir=self.store.path(s.name, label, key),
                partition_files=files,
            )
            meta = self.store.valid(s.name, label, key)
            problem = None
            if meta is not None and self.verify and s.name not in self.force:
                problem = artifact_problem(task.artifact_dir, meta)
                if problem is not None:
                    # same key: the recomputed folder takes the corrupt one's place
                    self.store.set_aside(task.artifact_dir)
                    meta = None
            if meta is not None and s.name not in self.force:
                task.cached_meta = meta
                self.published[task.id] = meta.get("published", {})
            if problem is not None:
                task.reason = f"failed verification: {problem}"
            else:
                task.reason = "cached" if task.cached else self.explain(task, s)
            tasks.append(task)
        self.tasks[s.name] = tasks
        self.fingerprints.save()
        return tasks

    def _upstream_facts(self, deps: list[str]) -> dict[str, dict[str, Any]]:
        """The recorded facts of every task upstream of ``deps`` (them
        included), by task id, read from their ``_meta.json``; an artifact
        not built yet (in a read-only plan) has None for each fact."""
        by_id = {t.id: t for ts in self.tasks.values() for t in ts}
        facts: dict[str, dict[str, Any]] = {}
        todo = list(deps)
        while todo:
            tid = todo.pop()
            if tid in facts:
                continue
            t = by_id[tid]
            meta = t.cached_meta or self.store.valid(t.stage, t.label, t.key) or {}
            facts[tid] = {"stage": t.stage, "partition": t.partition, **{f: meta.get(f) for f in UPSTREAM_FACTS},
                          **{f: meta[f] for f in OPTIONAL_UPSTREAM_FACTS if f in meta}}
            todo.extend(t.deps)
        return dict(sorted(facts.items()))

    # -- why a task runs -------------------------------------------------------

    def explain(self, task: Task, s: ResolvedStage) -> str:
        if s.name in self.force and self.store.valid(s.name, task.label, task.key):
            return "forced"
        prev = self.store.previous(s.name, task.label)
        if prev is None or "identity" not in prev:
            return "new"
        old = prev["identity"]
        new = task.identity
        if old.get("version") != new["version"]:
            return f"code version changed ({old.get('version')} -> {new['version']})"
        if old.get("params") != new["params"]:
            changed = sorted(
                k for k in set(old.get("params", {})) | set(new["params"])
                if old.get("params", {}).get(k) != new["params"].get(k)
            )
            return "params changed (" + ", ".join(changed) + ")"
        if old.get("external") != new["external"]:
            changed = sorted(
                k for k in set(old.get("external", {})) | set(new["external"])
                if old.get("external", {}).get(k) != new["external"].get(k)
            )
            shown = ", ".join(Path(c).name for c in changed[:3]) + (" ..." if len(changed) > 3 else "")
            return f"input changed ({shown})"
        if old.get("dataset") != new.get("dataset"):
            return "dataset manifest changed"
        if old.get("upstream") != new["upstream"]:
            ups = sorted(
                v["ref"] for k, v in new["upstream"].items() if old.get("upstream", {}).get(k) != v
            )
            return "upstream changed (" + ", ".join(ups) + ")"
        if old.get("upstream_meta") != new.get("upstream_meta"):
            old_facts, new_facts = old.get("upstream_meta") or {}, new.get("upstream_meta") or {}
            ids = sorted(k for k in set(old_facts) | set(new_facts) if old_facts.get(k) != new_facts.get(k))
            shown = ", ".join(ids[:3]) + (" ..." if len(ids) > 3 else "")
            return f"upstream facts changed ({shown})"
        if old.get("pipeline_file") != new.get("pipeline_file"):
            return f"pipeline file renamed ({old.get('pipeline_file')} -> {new.get('pipeline_file')})"
        return "artifact missing"
