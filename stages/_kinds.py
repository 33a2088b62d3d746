"""The artifact kinds of the built-in stages: for each, what an output of it
holds and how a consumer loads it (``ctx.load(name)``), through the
library's own readers. The engine knows kinds only by these names.

Handlers import their library inside ``load``, so that registering them
(importing the stages package) stays light.
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable

from fpgs_flow.engine import PathKind, register_kind


@dataclass(frozen=True)
class Kind:
    """A kind loaded by a library reader (and, with a ``writer``, saved by
    ``ctx.save``)."""

    what: str
    reader: Callable[[Path], Any]
    describer: Callable[[Path], str] | None = None
    writer: Callable[..., None] | None = None

    def load(self, path: Path) -> Any:
        return self.reader(Path(path))

    def save(self, path: Path, value: Any, **options: Any) -> None:
        if self.writer is None:
            raise TypeError(f"{self.what}: this kind is written by its library, not saved by ctx.save")
        self.writer(Path(path), value, **options)

    def describe(self, path: Path) -> str:
        return self.describer(Path(path)) if self.describer else f"{self.what} at {path}"


@dataclass(frozen=True)
class BlocksArtifact:
    """The block partitioner's ``blocks`` folder, read the way a consumer needs it."""

    path: Path

    def layout(self):
        """The whole layout (fpgs_flow.blocks.partition.BlockLayout), for the merge."""
        from fpgs_flow.blocks.manifest import read_blocks

        return read_blocks(self.path)

    def cameras(self):
        """Every block's cameras and box (BlockCameraTable), for a trainer."""
        from fpgs_flow.blocks.manifest import read_block_cameras

        return read_block_cameras(self.path)


@dataclass(frozen=True)
class AutoencoderArtifact:
    """A saved semantic autoencoder: the file, the model, the facts saved with it."""

    path: Path

    @property
    def file(self) -> Path:
        from fpgs_flow.semantics.autoencoder import autoencoder_file

        return autoencoder_file(self.path)

    def model(self):
        """The SemanticAutoencoder, in eval mode."""
        from fpgs_flow.semantics.autoencoder import load_autoencoder

        return load_autoencoder(self.path)  # already in eval mode

    def extra(self) -> dict:
        from fpgs_flow.semantics.autoencoder import autoencoder_extra

        return autoencoder_extra(self.path)


def _store(path: Path):
    from fpgs_flow.gaussians.store import GaussianStore, store_folder

    return GaussianStore.open(store_folder(path), "r")


def _describe_store(path: Path) -> str:
    s = _store(path)
    return f"Gaussian store of {s.n} Gaussians (SH degree {s.sh_degree}) at {s.path}"


def _manifest(path: Path):
    from fpgs_flow.data.manifest import load_manifest

    return load_manifest(path)


@dataclass(frozen=True)
class ManifestKind(Kind):
    """An ingest manifest, loaded in a task with the pipeline's current
    dataset root as the fallback for a recorded root that is not there (a
    project moved without its dataset, workers that mount it elsewhere)."""

    def load_in(self, path: Path, ctx: Any) -> Any:
        from fpgs_flow.data.manifest import load_manifest

        return load_manifest(Path(path), dataset_root=context_dataset_root(ctx), project=context_project(ctx))


def context_dataset_root(ctx: Any) -> str | None:
    """The pipeline's dataset root as the engine resolved it for the task
    (``ctx.dataset["root"]``), or None: the fallback of a manifest's root."""
    return (getattr(ctx, "dataset", None) or {}).get("root")


def context_project(ctx: Any) -> Path | None:
    """The pipeline's folder, against which a task records paths outside the
    workspace (``project:REL``), or None (a context built by hand)."""
    paths = getattr(ctx, "paths", None)
    return getattr(paths, "project", None)


def _open(module: str, cls: str, method: str, path: Path) -> Any:
    """``cls.method(path)``, ``module`` imported at this first load, not when the kinds register."""
    return getattr(getattr(importlib.import_module(module), cls), method)(path)


def _opener(module: str, cls: str, method: str = "open") -> Callable[[Path], Any]:
    """The reader of a kind that one classmethod of a library class loads."""
    return partial(_open, module, cls, method)


def _json(path: Path) -> Any:
    return json.loads(path.read_text())


def write_json(path: Path, value: Any, indent: int = 1) -> None:
    """A JSON document as the stages have always written theirs (keys in
    their order, ``indent`` spaces), so artifacts stay byte-identical."""
    Path(path).write_text(json.dumps(value, indent=indent))


KINDS = {
    "gaussians": Kind("a Gaussian store (GaussianStore, opened read-only)", _store, _describe_store),
    "manifest": ManifestKind("an ingest manifest (fpgs_flow.data.manifest.Manifest)", _manifest),
    "blocks": Kind("a block layout (BlocksArtifact: .layout(), .cameras())", BlocksArtifact),
    "features": Kind("a semantic feature store (FeatureStore)", _opener("fpgs_flow.semantics.features", "FeatureStore")),
    "autoencoder": Kind("a semantic autoencoder (AutoencoderArtifact: .model(), .file, .extra())", AutoencoderArtifact),
    "scene_cache": Kind("a scene style cache (SceneCache)", _opener("fpgs_flow.style.scene_cache", "SceneCache")),
    "style_dictionary": Kind("a style dictionary (StyleDictionary)", _opener("fpgs_flow.style.dictionary", "StyleDictionary", "load")),
    "views": Kind("rendered views (ViewSet; views.parquet beside the folder)", _opener("fpgs_flow.evaluation.views", "ViewSet")),
    "boxes": Kind("per-frame instance boxes (BoxTracks)", _opener("fpgs_flow.dynamic.boxes", "BoxTracks", "load")),
    "segments": Kind("a drive's segments along its trajectory (SegmentLayout)", _opener("fpgs_flow.dynamic.segments", "SegmentLayout", "load")),
    "lift_sums": Kind("one view part's sums of an average lift (LiftSums)", _opener("fpgs_flow.semantics.lift_store", "LiftSums")),
    "json": Kind("a JSON document (its parsed value)", _json, writer=write_json),
    "evaluation": Kind("the evaluation metrics (metrics.json, parsed)", _json, writer=write_json),
    "evaluation_part": Kind("one view part's evaluation sums of a style (part.json, parsed)", _json, writer=write_json),
    "figures": PathKind("a folder of PNG figures (its path)"),
    "frames": PathKind("a folder of rendered PNG frames (its path)"),
    "image": PathKind("a PNG image (its path)"),
    "ply": PathKind("a 3DGS .ply file (its path)"),
    "video": PathKind("an mp4 video (its path; empty when disabled)"),
    "dataset": PathKind("a dataset folder: COLMAP, KITTI-360 or nerfstudio layout (its path)"),
}

for _name, _handler in KINDS.items():
    register_kind(_name, _handler)
