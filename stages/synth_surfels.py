"""Stage ``synth_surfels``: the surfel stand-in for a trained scene of a
synthetic city (placed from its ground truth, then fitted to its training
views as ``fit`` asks), written as the ``scene.ply`` output. The dataset is
the ``dataset`` input (a ``synth`` output), else the pipeline dataset's
root; every file under it is part of the task's key."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from pydantic import BaseModel, ConfigDict, Field

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage


class SurfelFitParams(BaseModel):
    """The fit's knobs of :class:`fpgs_flow.samples.surfel_fit.SurfelFit` that a
    manifest sets (its other rates keep their defaults)."""

    model_config = ConfigDict(extra="forbid")
    epochs: int = Field(0, ge=0, le=1000, strict=True)
    lr_scale: float = Field(1.0, ge=0.01, le=100.0, allow_inf_nan=False)
    anneal_epochs: int = Field(0, ge=0, le=1000, strict=True)
    anneal_lr_scale: float = Field(1.0, ge=0.01, le=100.0, allow_inf_nan=False)


class SynthSurfelsParams(StageParams):
    gaussians: int = Field(1_000_000, ge=1, le=10**9, strict=True)  # the README example's count; a recipe sets the manifest's
    fit: SurfelFitParams = Field(default_factory=SurfelFitParams)


def _root(ctx_dataset: Mapping[str, Any] | None, given: Path | None) -> Path | None:
    if given is not None:
        return given
    root = (ctx_dataset or {}).get("root")
    return Path(root) if root else None


def _external_inputs(params: SynthSurfelsParams, dataset: Mapping[str, Any] | None, partition: Mapping[str, str]) -> list[Path]:
    root = _root(dataset, None)
    return sorted(p for p in root.rglob("*") if p.is_file()) if root is not None and root.is_dir() else []


@stage("synth_surfels", version="1", params=SynthSurfelsParams,
       inputs={"dataset": Input("dataset", required=False)}, outputs={"scene.ply": "ply"},
       partitioning="none", external_inputs=_external_inputs)
def synth_surfels(ctx: StageContext[SynthSurfelsParams]) -> None:
    """Place (and fit) about ``gaussians`` surfels of the synthetic city."""
    from fpgs_flow.samples.surfel_fit import SurfelFit
    from fpgs_flow.samples.surfel_scene import write_surfel_scene

    p = ctx.params
    given = ctx.single_input("dataset")
    root = _root(ctx.dataset, Path(given) if given is not None else None)
    if root is None:
        raise StageError("synth_surfels needs a 'dataset' input or a pipeline dataset with a root")
    facts = write_surfel_scene(root, ctx.output("scene.ply"), p.gaussians, progress=ctx.progress,
                               fit=SurfelFit(**p.fit.model_dump()))
    ctx.record(**{k: v for k, v in facts.items() if isinstance(v, (int, float, str))})
