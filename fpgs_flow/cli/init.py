"""``fpgs-flow init``: write a data manifest and a pipeline for your own
capture (see :mod:`fpgs_flow.scaffold.project`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .error_boundary import fail, guarded
from .outputs import OVERWRITE, check_files


def init_cmd(
    colmap: Optional[Path] = typer.Option(None, "--colmap", help="a COLMAP dataset folder (images/, sparse/0)"),
    kitti360: Optional[Path] = typer.Option(None, "--kitti360", help="a KITTI-360 root (calibration/, data_poses/, data_2d_raw/)"),
    sequence: list[str] = typer.Option([], "--sequence", help="with --kitti360: a sequence (repeatable)"),
    nerfstudio: Optional[Path] = typer.Option(None, "--nerfstudio", help="a nerfstudio dataset folder (transforms.json)"),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="a dataset folder of any registered reader, a plugin's too (the reader is detected, or named with --reader)"),
    reader_name: Optional[str] = typer.Option(None, "--reader", help="with --dataset: the reader that reads it (default: detected from the folder)"),
    ply: Optional[Path] = typer.Option(None, "--ply", help="a scene trained elsewhere: import it instead of reconstructing"),
    ply_format: str = typer.Option("inria", "--ply-format", help="the .ply's trainer: inria, gsplat or nerfstudio"),
    transforms: Optional[Path] = typer.Option(None, "--transforms", help="with --ply: nerfstudio's dataparser_transforms.json"),
    styles: Path = typer.Option(..., "--styles", help="a folder with one sub-folder of reference images (or one image) per style"),
    out: Path = typer.Option(Path("pipeline.yaml"), "--out", help="the pipeline file to write (its data manifest goes to data_manifests/ beside it)"),
    preset: str = typer.Option("full", "--preset", help="full: the libraries' training defaults; quick: a short first run that checks the setup end to end"),
    overwrite: bool = OVERWRITE,
    verbose: bool = typer.Option(False, "--verbose", "-v", help="show tracebacks"),
) -> None:
    """Write a data manifest and a pipeline for a dataset folder and a style folder; the semantic encoder is picked from what is there."""
    from fpgs_flow.scaffold.project import Capture, init_project

    from fpgs_flow.data.readers import detect_reader, get_reader

    given = [(r, p) for r, p in (("colmap", colmap), ("kitti360", kitti360), ("nerfstudio", nerfstudio), ("", dataset))
             if p is not None]
    if len(given) != 1:
        fail("give exactly one of --colmap ROOT, --kitti360 ROOT --sequence SEQ, --nerfstudio ROOT, --dataset ROOT [--reader NAME]")
    if reader_name is not None and dataset is None:
        fail("--reader goes with --dataset")
    if ply_format not in ("inria", "gsplat", "nerfstudio"):
        fail(f"--ply-format {ply_format!r}: choose inria, gsplat or nerfstudio")
    if sequence and given[0][0] not in ("kitti360", ""):  # --dataset: its reader says (init_project checks)
        fail("--sequence goes with --kitti360")
    if out.suffix not in (".yaml", ".yml"):
        fail(f"--out {out}: give a .yaml file name for the pipeline")
    reader, root = given[0]
    if not reader:
        reader = guarded(verbose, lambda: get_reader(reader_name).name if reader_name else detect_reader(root))

    def absolute(p: Path | None) -> Path | None:
        return None if p is None else p.expanduser().resolve()

    cap = Capture(reader=reader, root=absolute(root), styles=absolute(styles), sequences=list(sequence),  # type: ignore[arg-type]
                  ply=absolute(ply), ply_format=ply_format, transforms=absolute(transforms),  # type: ignore[arg-type]
                  flag="--dataset" if dataset is not None else None)
    target = absolute(out)
    result, texts = guarded(verbose, lambda: init_project(cap, target, preset))  # type: ignore[arg-type]
    check_files(texts, overwrite)

    def write() -> None:
        for path, text in texts.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)

    guarded(verbose, write)
    typer.echo(f"wrote {result.dataset} (the data manifest)")
    typer.echo(f"wrote {result.pipeline}: {len(result.styles)} style(s) ({', '.join(result.styles)}), "
               f"semantic encoder: {result.semantic}")
    for w in result.warnings:
        typer.echo(f"warning: {w}", err=True)
    run = "batch-stylize" if get_reader(reader).per_sequence else "run"
    typer.echo(f"next: fpgs-flow {run} {out}")


def register(app: typer.Typer) -> None:
    app.command("init")(init_cmd)
