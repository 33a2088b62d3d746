"""Pipeline text for small projects on the synthetic city (``fpgs-flow synth
city``): its dataset manifest and the runs of stages that the tests, the
benchmarks and tools/hostile_round.py build their pipelines from, so that a
stage's renamed input is changed in one place. What comes out is the YAML a
user writes (block style, one stage after another); the callers choose the
counts and iterations."""

from __future__ import annotations

from pathlib import Path

#: the first stage of every city pipeline
INGEST = "  - {name: ingest, uses: ingest}\n"


#: the city's one style, its references as the synthetic city writes them
SUNSET = "styles: {sunset: ds/styles/sunset/images/*.png}\n"


def pipeline_head(workspace: str = "ws", dataset: str = "city.yaml", extra: str = "") -> str:
    """A city pipeline's top lines up to its ingest stage; ``extra``: more
    top-level lines (``SUNSET``, ``view_chunks``) before the stages."""
    return f"workspace: {workspace}\ndataset: {dataset}\n{extra}stages:\n{INGEST}"


def city_manifest(root: str | Path = "ds", extra: str = "") -> str:
    """The dataset manifest of a city at ``root`` (its one sequence, every 8th
    view held out), followed by ``extra`` (more lines of the manifest)."""
    return f"name: city\nreader: colmap\nroot: {root}\nsequences: ['0']\ntest_every: 8\n{extra}"


def stage(name: str, uses: str, *, partition: str | None = None, inputs: str | None = None,
          params: str | None = None) -> str:
    """One stage of a pipeline's ``stages`` list; ``inputs`` and ``params`` are
    what goes inside their braces."""
    lines = [f"  - name: {name}", f"    uses: {uses}"]
    if partition is not None:
        lines.append(f"    partition: {partition}")
    if inputs is not None:
        lines.append(f"    inputs: {{{inputs}}}")
    if params is not None:
        lines.append(f"    params: {{{params}}}")
    return "\n".join(lines) + "\n"


def block_stages(reconstruct: str, grid: str = "[2, 1]", prior: str | None = None) -> str:
    """partition into a ``grid`` of blocks, a reconstruction per block
    (``reconstruct``: its params) and their merge; ``prior``: the params of a
    reconstruction of the whole scene that every block starts from."""
    text = stage("partition", "partition", inputs="manifest: ingest.manifest", params=f"grid: {grid}")
    blocks = "manifest: ingest.manifest, blocks: partition.blocks"
    if prior is not None:
        text += stage("prior", "reconstruct", inputs="manifest: ingest.manifest", params=prior)
        blocks += ", prior: prior.store"
    return (text + stage("reconstruct", "reconstruct", partition="block", inputs=blocks, params=reconstruct)
            + stage("merge", "merge", inputs="blocks: partition.blocks, stores: reconstruct.store"))


#: the label maps as features (no encoder network to load)
LABEL_FEATURES = stage("features", "features", inputs="manifest: ingest.manifest", params="encoder: {name: labels}")

_LIFT_INPUTS = "manifest: ingest.manifest, features: features, autoencoder: autoencoder"


def chunked_lift(gaussians: str, name: str = "lift") -> str:
    """The lift of city scale: ``lift_views`` sums the features of each view
    chunk onto the indexed ``gaussians`` store, then ``name`` reduces the sums
    per block."""
    return (stage("lift_views", "lift_views", partition="chunk", inputs=f"gaussians: {gaussians}, {_LIFT_INPUTS}")
            + stage(name, "lift", partition="block",
                    inputs=f"gaussians: {gaussians}, {_LIFT_INPUTS}, sums: lift_views.sums",
                    params="method: average, debug: false"))
