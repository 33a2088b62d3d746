"""The pipeline that makes a synthetic dataset manifest's data: its
``synthetic:`` block as stages (``synth``, and ``synth_surfels`` for a
city's surfel scene), published at the manifest's ``root`` and
``scene.ply``.

Loading a manifest never generates anything: while the data is missing it
names this pipeline (:class:`fpgs_flow.engine.partitions.DatasetNotReady`),
and the commands that write run it first. The generated files are then
artifacts like any other (cached, recorded, committed whole), so a run
killed during generation leaves nothing that a later run takes as done.

The pipeline lives beside the root, in ``.fpgs-flow-samples/<root name>/``,
with its own workspace, and can be run by hand like any pipeline.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fpgs_flow.data.dataset_spec import SURFEL_FIT_DEFAULTS


RECIPE_FOLDER = ".fpgs-flow-samples"


def recipe_path(root: Path) -> Path:
    """Where the pipeline that makes ``root`` is written."""
    return root.parent / RECIPE_FOLDER / root.name / "pipeline.yaml"


def surfel_fit_params(synthetic: Mapping[str, Any]) -> dict[str, Any]:
    """The ``synth_surfels`` stage's ``fit`` params that a manifest's
    ``surfel_fit_*`` knobs ask for (those not at their default)."""
    return {knob[len("surfel_fit_"):]: synthetic[knob] for knob, default in SURFEL_FIT_DEFAULTS.items()
            if synthetic.get(knob, default) != default}


def dataset_recipe(spec: Mapping[str, Any]) -> tuple[Path, dict[str, Any]]:
    """The pipeline (path, mapping) that makes what a synthetic manifest
    ``spec`` (as :func:`fpgs_flow.data.dataset_spec.load_dataset_spec`
    returns it) lacks: the dataset at ``root``, then the surfel scene."""
    root = Path(spec["root"])
    syn = spec["synthetic"]
    path = recipe_path(root)
    here = path.parent
    stages: list[dict[str, Any]] = []
    publish: dict[str, str] = {}
    recipe: dict[str, Any] = {"workspace": "workspace"}
    # a root that is a real folder was made by hand (or by an older version):
    # used as it is; otherwise the synth stage makes it (cached once made)
    if root.is_dir() and not root.is_symlink():
        recipe["dataset"] = os.path.relpath(root, here)
    else:
        stages.append({"name": "synth", "uses": "synth",
                       "params": {"kind": syn["kind"], "size": syn["size"], "seed": syn["seed"]}})
        publish[os.path.relpath(root, here)] = "synth.dataset"
    scene = spec.get("scene") or {}
    if syn.get("surfels") is not None and scene.get("ply"):
        ply = Path(scene["ply"])
        surfels: dict[str, Any] = {"name": "surfels", "uses": "synth_surfels",
                                   "params": {"gaussians": syn["surfels"]}}
        fit = surfel_fit_params(syn)
        if fit:
            surfels["params"]["fit"] = fit
        if stages:
            surfels["inputs"] = {"dataset": "synth.dataset"}
        stages.append(surfels)
        publish[os.path.relpath(ply, here)] = "surfels.scene.ply"
    recipe.update(stages=stages, publish=publish, publish_outside_project=True, scheduler={"workers": 0})
    return path, recipe


def recipe_header(spec: Mapping[str, Any]) -> str:
    """The comment at the top of the recipe file."""
    source = spec.get("spec_path")
    if source:  # relative: the project stays movable
        source = os.path.relpath(source, recipe_path(Path(spec["root"])).parent)
    return (f"# Written by fpgs-flow from {source or 'a dataset manifest'}'s synthetic block:\n"
            "# the stages that generate this dataset (`fpgs-flow run` of a pipeline on that\n"
            "# manifest runs it first; it can also be run by hand).\n")
