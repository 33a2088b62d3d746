"""The plan-time partition dimensions of the built-in stages, and the reader
of dataset manifests: the domain knowledge the engine does not have.

- ``sequence``: the dataset manifest's ``sequences``;
- ``style``: the pipeline's ``styles:`` (or the command line's ``--styles``),
  else the dataset manifest's ``references``; each style stands for its
  reference images, which are fingerprinted into the keys of its tasks.
- ``chunk``: the pipeline's ``view_chunks: N``: N parts of the views a
  render selects (``c000of008`` ...), rendered as parallel tasks and joined
  by ``collect_views``.
"""

from __future__ import annotations

import glob
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field

from fpgs_flow.engine import dataset_loader, dimension
from fpgs_flow.engine.partitions import DatasetNotReady, DimensionSource
from fpgs_flow.engine.yamlsource import PipelineError, located_error
from fpgs_flow.imagefiles import IMAGE_SUFFIXES
from fpgs_flow.recorded_paths import logical_path

#: what ``styles:`` may hold: style name -> image paths/globs, or one folder
#: (each image or sub-folder of images is one style)
StylesConfig = dict[str, list[str] | str] | str | None


@dataset_loader(unkeyed=("references", "root", "root_url", "spec_path", "scene.ply", "scene.transforms"))
def read_dataset(path: Path) -> dict[str, Any]:
    """A dataset manifest, validated, with ``root`` made absolute; a folder
    is a dataset root whose reader is detected at ingest. A synthetic
    manifest whose data is missing names the pipeline that makes it."""
    if path.is_dir():
        return {"name": path.name, "root": str(path)}
    from fpgs_flow.data.dataset_spec import load_dataset_spec

    spec = dict(load_dataset_spec(path))
    if spec.get("pending"):
        from fpgs_flow.samples.recipe import dataset_recipe, recipe_header

        recipe_path, recipe = dataset_recipe(spec)
        raise DatasetNotReady(f"{spec['pending']}; its stages: {recipe_path}", recipe_path, recipe,
                              recipe_header(spec))
    root = spec.get("root")
    if root is not None and not Path(str(root)).is_absolute():
        spec["root"] = str(logical_path(path.parent / str(root)))
    return spec


# a sequence's tasks are keyed by its own entry of ``sequences``: adding one re-runs no other
@dimension("sequence", dataset_key="sequences", missing="the dataset manifest lists no sequences")
def sequences(src: DimensionSource) -> dict[str, list[Path]]:
    seqs = (src.dataset or {}).get("sequences") or []
    return {str(q["name"]) if isinstance(q, dict) else str(q): [] for q in seqs}


@dimension("style", key="styles", schema=StylesConfig, missing="the pipeline defines no styles")
def styles(src: DimensionSource) -> dict[str, list[Path]]:
    if src.override is not None:
        out = expand_styles(styles_override(src.override), Path.cwd(), src.path, src.lines)
    else:
        out = expand_styles(src.value, src.base, src.path, src.lines)
    refs = (src.dataset or {}).get("references")
    if not out and refs:
        ref_base = src.dataset_path.parent if src.dataset_path else src.base
        out = expand_styles(refs, ref_base, src.dataset_path or src.path, {})
    return out


#: ``view_chunks:``: into how many parallel tasks a chunked render splits its views
ViewChunks = Annotated[int, Field(strict=True, ge=1, le=4096)] | None


@dimension("chunk", key="view_chunks", schema=ViewChunks,
           missing="the pipeline sets no view_chunks (view_chunks: N splits the rendered views into N tasks)")
def view_chunks(src: DimensionSource) -> dict[str, list[Path]]:
    from fpgs_flow.evaluation.views import chunk_label

    n = src.value or 0
    return {chunk_label(i, n): [] for i in range(n)}


def styles_override(styles: str | list[str]) -> StylesConfig:
    """``--styles``: a folder, or image paths/globs, each one style named by
    its file stem."""
    if isinstance(styles, str):
        return styles
    out: dict[str, list[str] | str] = {}
    for pattern in styles:
        for match in sorted(glob.glob(str(Path(pattern).expanduser()))) or [pattern]:
            name = Path(match).stem
            if name in out:
                raise PipelineError(
                    f"--styles: two reference images are both named {name!r} ({out[name][0]}, {match});"
                    " rename one or pass a folder of style folders"
                )
            out[name] = [str(Path(match).resolve())]
    return out


def expand_styles(styles: StylesConfig, base: Path, cfg_path: Path, lines: Mapping[tuple, int]) -> dict[str, list[Path]]:
    """Style name -> its image files; a bad folder or a glob that matches
    nothing is a one-line error at ``styles`` of ``cfg_path``."""
    if styles is None:
        return {}
    if isinstance(styles, str):
        return _style_folder((base / styles).resolve(), cfg_path, lines)
    out: dict[str, list[Path]] = {}
    for name, spec in styles.items():
        patterns = [spec] if isinstance(spec, str) else list(spec)
        files: list[Path] = []
        for pat in patterns:
            matches = sorted(Path(p) for p in glob.glob(str(base / pat)))
            if not matches:
                raise located_error(cfg_path, lines, ("styles", name), f"no file matches {pat!r}")
            files.extend(logical_path(m) for m in matches)
        out[str(name)] = files
    return out


def _style_folder(folder: Path, cfg_path: Path, lines: Mapping[tuple, int]) -> dict[str, list[Path]]:
    if not folder.is_dir():
        raise located_error(cfg_path, lines, ("styles",), f"styles folder {folder} does not exist")
    out: dict[str, list[Path]] = {}
    for entry in sorted(folder.iterdir()):
        if entry.is_dir():
            # a style folder holds its images, or an images/ folder (beside semantics/)
            holder = entry / "images" if (entry / "images").is_dir() else entry
            imgs = sorted(p for p in holder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if imgs:
                out[entry.name] = imgs
        elif entry.suffix.lower() in IMAGE_SUFFIXES:
            out[entry.stem] = [entry]
    if not out:
        raise located_error(cfg_path, lines, ("styles",), f"styles folder {folder} holds no images")
    return out
