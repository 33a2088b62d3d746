"""What a pipeline's viewer shows, found through the engine without running it.

The pipeline is planned read-only (as ``fpgs-flow status`` does) and only
cached artifacts are taken, by the kinds their stages declare:

- the **stylised scenes**: the last stage with a ``gaussians`` output that
  is partitioned by ``style`` (``stylize``), one per style;
- the **original scene**: the ``gaussians`` input of that stage (``lift``'s
  store), else the last ``gaussians`` output of the pipeline;
- the **cameras**: a ``manifest`` output (``ingest``); the **block layout**: a
  ``blocks`` output (``partition``); the **boxes** of a 4D scene: a
  ``boxes`` output (``reconstruct_4d``).

A pipeline partitioned by ``sequence`` shows one sequence (the first cached
one, or the one asked for).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpgs_flow.errors import UserInputError


@dataclass
class ViewerContent:
    """Paths of the artifacts to show (outputs, as the kinds load them)."""

    original: Path
    original_label: str = "original"
    styles: dict[str, Path] = field(default_factory=dict)
    manifest: Path | None = None
    blocks: Path | None = None
    boxes: Path | None = None
    sequence: str | None = None

    @property
    def scenes(self) -> dict[str, Path]:
        """Every scene by the name the style control shows."""
        return {self.original_label: self.original, **self.styles}


def _outputs_of(stage, kind: str) -> list[str]:
    return [o for o, k in stage.type.output_kinds.items() if k == kind]


def _matching(tasks, sequence: str | None):
    return [t for t in tasks if sequence is None or t.partition.get("sequence", sequence) == sequence]


def _one_cached(tasks, stage, out: str, sequence: str | None) -> Path | None:
    cached = [t for t in _matching(tasks, sequence) if t.cached]
    if len(cached) > 1:
        extra = sorted({k for t in cached for k in t.partition if k != "sequence"})
        raise UserInputError(f"stage {stage.name!r} has {len(cached)} partitions ({', '.join(extra)}): "
                             "the viewer shows one scene per style; view one with --scene")
    return cached[0].artifact_dir / out if cached else None


def find_content(pipeline_file: str | Path, sequence: str | None = None, workspace: str | None = None) -> ViewerContent:
    """The cached artifacts of ``pipeline_file`` the viewer shows (see the
    module doc); ``workspace`` replaces the file's (an ``s3://`` one's
    artifacts are fetched into the client's folder once)."""
    from fpgs_flow.engine.config import load_pipeline

    p = load_pipeline(Path(pipeline_file), workspace=workspace)
    content = _find(p, pipeline_file, sequence)
    if p.remote is not None:
        from fpgs_flow.engine.remote_artifacts import local_copy

        mirror = p.workspace / "mirror"
        for attr in ("original", "manifest", "blocks", "boxes"):
            if getattr(content, attr, None) is not None:
                setattr(content, attr, local_copy(getattr(content, attr), mirror))
        content.styles = {k: local_copy(v, mirror) for k, v in content.styles.items()}
    return content


def _find(p: Any, pipeline_file: str | Path, sequence: str | None) -> ViewerContent:
    from fpgs_flow.engine.plan import Planner

    planner = Planner(p, read_only=True)
    tasks = {}
    for s in p.stages:
        if planner.can_expand(s):
            tasks[s.name] = planner.expand(s)
    run_first = f"run `fpgs-flow run {pipeline_file}` first"
    with_stores = [s for s in p.stages if _outputs_of(s, "gaussians")]
    if not with_stores:
        raise UserInputError(f"{pipeline_file}: no stage writes a Gaussian store, nothing to view")
    styled = [s for s in with_stores if "style" in s.dims]
    style_stage = styled[-1] if styled else None
    orig_stage, orig_out = _original(p, style_stage, [s for s in with_stores if "style" not in s.dims])
    orig_tasks = tasks.get(orig_stage.name, [])
    if sequence is None and "sequence" in orig_stage.dims:
        seqs = sorted({t.partition["sequence"] for t in orig_tasks if t.cached})
        sequence = seqs[0] if seqs else None
    original = _one_cached(orig_tasks, orig_stage, orig_out, sequence)
    if original is None:
        where = f" (sequence {sequence})" if sequence else ""
        raise UserInputError(f"{pipeline_file}: the {orig_stage.name!r} stage's Gaussian store is not built{where}; {run_first}")
    content = ViewerContent(original, orig_stage.name, sequence=sequence)
    if style_stage is not None:
        out = _outputs_of(style_stage, "gaussians")[0]
        for t in _matching(tasks.get(style_stage.name, []), sequence):
            if t.cached:
                content.styles[t.partition["style"]] = t.artifact_dir / out
    for kind, attr in (("manifest", "manifest"), ("blocks", "blocks"), ("boxes", "boxes")):
        for s in p.stages:
            outs = _outputs_of(s, kind)
            if outs and s.name in tasks and set(s.dims) <= {"sequence"}:
                found = _one_cached(tasks[s.name], s, outs[0], sequence)
                if found is not None:
                    setattr(content, attr, found)
    return content


def _original(p, style_stage, plain_stores) -> tuple:
    """(stage, output) of the scene the stylised ones were made from."""
    if style_stage is not None:
        for name, ref in sorted(style_stage.inputs.items()):
            if style_stage.type.input_kinds.get(name) == "gaussians":
                up = p.stage(ref.stage)
                outs = [ref.output] if ref.output else _outputs_of(up, "gaussians")
                if outs:
                    return up, outs[0]
    if not plain_stores:
        raise UserInputError(f"{p.path}: no Gaussian store outside the style partitions, nothing to compare with")
    return plain_stores[-1], _outputs_of(plain_stores[-1], "gaussians")[0]


def local_content(scenes: list[Path], manifest: Path | None = None) -> ViewerContent:
    """What ``fpgs-flow view --scene A --scene B ... [--manifest M]`` shows:
    each store or .ply by its name, the first as the scene the others are
    compared with."""
    names: dict[str, Path] = {}
    for s in scenes:
        path = Path(s)
        stem = path.stem if path.suffix.lower() == ".ply" else path.name
        if stem in ("store", "scene") and path.parent.name:  # `fpgs-flow stylize --out NAME` writes NAME/store
            stem = path.parent.name
        name, k = stem, 2
        while name in names:  # two files of one name: number them
            name, k = f"{stem} ({k})", k + 1
        names[name] = Path(s)
    first = next(iter(names))
    return ViewerContent(names.pop(first), first, styles=names, manifest=manifest)
