"""``fpgs-flow init``: a data manifest and a pipeline for a user's own capture.

From a dataset folder (any registered reader's layout: COLMAP, KITTI-360,
nerfstudio or a plugin's, see :mod:`fpgs_flow.data.readers`), an optional
scene trained elsewhere (.ply) and a folder of style references, write

- ``data_manifests/<name>.yaml`` beside the pipeline: the reader, the root,
  the sequences and the ``scene:`` block, every path relative to that file;
- ``<name>.yaml``: the pipeline, modelled on the repository's
  ``pipeline.yaml`` (a reader of one scene, COLMAP / nerfstudio: reconstruct
  or import, semantic field, stylise, render, evaluate, report) or
  ``pipeline_drive.yaml`` (a per-sequence reader, KITTI-360: per-sequence 4D
  reconstruction, ``batch-stylize``).

The semantic encoder is picked from what is there: label maps -> ``labels``
(exact, offline); DINO weights found -> ``dino_vits8``; else the pipeline
stylises without semantic matching, and says so (a warning here, and the
report's title).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from fpgs_flow.data.readers import DatasetReader, get_reader
from fpgs_flow.errors import UserInputError
from fpgs_flow.imagefiles import IMAGE_SUFFIXES
from fpgs_flow.recorded_paths import relative_path

#: a registered reader's name
Reader = str
Semantic = Literal["labels", "dino_vits8", "off"]

#: reconstruct / autoencoder knobs per preset: ``full`` is the libraries'
#: defaults; ``quick`` a fast first run that checks the setup end to end
#: (minutes on a small capture; blurry results) before the long one
PRESETS: dict[str, dict[str, str]] = {
    "full": {"reconstruct": "{}", "reconstruct_4d": "{sh_degree: 1}", "autoencoder": "{}"},
    "quick": {
        "reconstruct": "{iterations: 300, densify_from: 50, densify_every: 50, densify_until: 250, "
                       "opacity_reset_every: 0, sky_points: 500}",
        "reconstruct_4d": "{iterations: 300, sh_degree: 1, densify_from: 50, densify_every: 50, densify_until: 250, "
                          "opacity_reset_every: 100000}",
        "autoencoder": "{epochs: 1, min_steps: 30, max_pixels_per_step: 2048}",
    },
}

NO_SEMANTICS = ("no label maps or DINO weights were found: the scene is stylised without semantic matching "
                "(global AdaIN); add label maps or set FPGS_FLOW_WEIGHTS to a folder with "
                "dino_deitsmall8_300ep_pretrain.pth and run init again")


@dataclass
class Capture:
    """What the user pointed ``init`` at."""

    reader: Reader
    root: Path
    styles: Path
    sequences: list[str] = field(default_factory=list)
    ply: Path | None = None
    ply_format: Literal["inria", "gsplat", "nerfstudio"] = "inria"
    transforms: Path | None = None
    #: the option that named the folder, for messages (default ``--<reader>``)
    flag: str | None = None
    #: a root on an object store (``s3://...``): ``root`` is then this machine's mirror of it,
    #: read to detect the layout, and the manifest names the URL
    root_url: str | None = None

    @property
    def root_name(self) -> str:
        """The root as the user gave it (its URL, not the mirror's folder)."""
        return self.root_url or str(self.root)


@dataclass
class InitResult:
    pipeline: Path
    dataset: Path
    semantic: Semantic
    styles: list[str]
    warnings: list[str]


def style_names(folder: Path) -> list[str]:
    """The styles of a folder, as the pipeline's ``styles:`` reads it: each
    sub-folder of images (or of an ``images/`` folder) and each image is one."""
    if not folder.is_dir():
        raise UserInputError(f"--styles {folder}: not a folder; give a folder with one sub-folder (or image) per style")
    names = []
    for entry in sorted(folder.iterdir()):
        holder = entry / "images" if (entry / "images").is_dir() else entry
        if entry.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in holder.iterdir()):
            names.append(entry.name)
        elif entry.is_file() and entry.suffix.lower() in IMAGE_SUFFIXES:
            names.append(entry.stem)
    if not names:
        raise UserInputError(f"--styles {folder}: holds no images; put each style's reference images in a sub-folder")
    return names


def _reader(cap: Capture) -> DatasetReader:
    return get_reader(cap.reader)


def has_label_maps(cap: Capture) -> bool:
    """Whether the capture has per-frame label maps (where its reader looks for them)."""
    return _reader(cap).has_label_maps(cap.root, cap.sequences)


def dino_weights_found() -> bool:
    """Whether the DINO ViT-S/8 weights are where the encoder looks without
    downloading ($FPGS_FLOW_WEIGHTS, then the download cache)."""
    from fpgs_flow.semantics.dino import DINO_VITS8
    from fpgs_flow.semantics.weights import WEIGHTS_ENV, cache_dir

    env = os.environ.get(WEIGHTS_ENV)
    places = ([Path(env).expanduser()] if env else []) + [cache_dir()]
    return any((p / DINO_VITS8.file_name).is_file() for p in places)


def pick_semantic(cap: Capture) -> Semantic:
    if has_label_maps(cap):
        return "labels"
    return "dino_vits8" if dino_weights_found() else "off"


def check_capture(cap: Capture) -> None:
    """One-line errors for a folder that does not hold what its option says."""
    reader = _reader(cap)
    flag = cap.flag or f"--{cap.reader}"
    if not cap.root.is_dir():
        raise UserInputError(f"{flag} {cap.root_name}: not a folder")
    if not reader.detect(cap.root):
        raise UserInputError(f"{flag} {cap.root_name}: no {reader.layout} there; is it a {cap.reader} dataset folder?")
    if reader.per_sequence:
        if not cap.sequences:
            raise UserInputError(f"{flag} needs at least one --sequence (it has "
                                 f"{', '.join(reader.sequences(cap.root)) or 'none'})")
        for s in cap.sequences:
            if s not in reader.sequences(cap.root):
                raise UserInputError(f"--sequence {s}: not a sequence of {cap.root_name} (it has "
                                     f"{', '.join(reader.sequences(cap.root)) or 'none'})")
        if cap.ply is not None:
            raise UserInputError(f"--ply goes with a reader of one scene, not {cap.reader} (its sequences are "
                                 f"reconstructed in 4D)")
    elif cap.sequences:
        raise UserInputError(f"--sequence goes with a per-sequence reader, not {cap.reader}")
    for opt, p in (("--ply", cap.ply), ("--transforms", cap.transforms)):
        if p is not None and not p.is_file():
            raise UserInputError(f"{opt} {p}: file not found")
    if cap.transforms is not None and cap.ply is None:
        raise UserInputError("--transforms goes with --ply (it maps a nerfstudio .ply into the dataset frame)")


def dataset_text(cap: Capture, name: str, at: Path) -> str:
    """The data manifest written at ``at`` (its paths relative to it)."""
    base = at.parent
    lines = [f"# written by `fpgs-flow init` for {name}; paths are relative to this file",
             f"name: {name}", f"reader: {cap.reader}", f"root: {cap.root_url or relative_path(cap.root, base)}"]
    reader = _reader(cap)
    if reader.per_sequence:
        lines += [f"sequences: {json.dumps(cap.sequences)}", *reader.init_lines]
    else:
        lines.append('sequences: ["0"]')
    lines.append("test_every: 8            # every 8th frame is a test view (0: none)")
    if cap.ply is not None:
        transforms = relative_path(cap.transforms, base) if cap.transforms is not None else "null"
        lines.append(f"scene: {{ply: {relative_path(cap.ply, base)}, format: {cap.ply_format}, transforms: {transforms}}}")
    return "\n".join(lines) + "\n"


def _encoder(semantic: Semantic) -> str:
    return "{name: labels}" if semantic == "labels" else "{name: dino_vits8}"


def pipeline_text(cap: Capture, name: str, dataset_rel: str, styles_rel: str, semantic: Semantic, preset: str) -> str:
    """The pipeline for ``cap`` (see the module docstring)."""
    from .templates import drive_pipeline, scene_pipeline

    title = f"fpgs-flow: {name}" + (" (semantic matching off: no label maps or DINO weights were found)"
                                    if semantic == "off" else "")
    head = (f"# written by `fpgs-flow init` ({cap.reader}, semantic: {semantic}, preset: {preset})\n"
            f"#   fpgs-flow run {name}.yaml\n"
            f"workspace: workspace/{name}\ndataset: {dataset_rel}\n"
            f"# one style per sub-folder (or image) of this folder\nstyles: {styles_rel}\n\n")
    if _reader(cap).per_sequence:
        return head + drive_pipeline(semantic, _encoder(semantic), PRESETS[preset])
    return head + scene_pipeline(semantic, _encoder(semantic), PRESETS[preset], imported=cap.ply is not None,
                                 title=json.dumps(title))


def init_project(cap: Capture, out: Path, preset: str = "full") -> tuple[InitResult, dict[Path, str]]:
    """What ``fpgs-flow init`` writes: the result and file -> text (nothing
    is written here; the command checks its outputs first)."""
    if preset not in PRESETS:
        raise UserInputError(f"--preset {preset!r}: choose one of {', '.join(PRESETS)}")
    check_capture(cap)
    styles = style_names(cap.styles)
    name = out.stem
    dataset_file = out.parent / "data_manifests" / f"{name}.yaml"
    semantic = pick_semantic(cap)
    texts = {
        dataset_file: dataset_text(cap, name, dataset_file),
        out: pipeline_text(cap, name, relative_path(dataset_file, out.parent), relative_path(cap.styles, out.parent),
                           semantic, preset),
    }
    warnings = [NO_SEMANTICS] if semantic == "off" else []
    return InitResult(out, dataset_file, semantic, styles, warnings), texts
