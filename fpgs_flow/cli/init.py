"""``fpgs-flow init``: write a data manifest and a pipeline for your own
capture (see :mod:`fpgs_flow.scaffold.project`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .error_boundary import fail, guarded
from .outputs import OVERWRITE, check_files


def init_cmd(
    colmap: Optional[str] = typer.Option(None, "--colmap", help="a COLMAP dataset folder (images/, sparse/0), or its s3:// (any object-store) URL"),
    kitti360: Optional[str] = typer.Option(None, "--kitti360", help="a KITTI-360 root (calibration/, data_poses/, data_2d_raw/)"),
    sequence: list[str] = typer.Option([], "--sequence", help="with --kitti360: a sequence (repeatable)"),
    nerfstudio: Optional[str] = typer.Option(None, "--nerfstudio", help="a nerfstudio dataset folder (transforms.json)"),
    dataset: Optional[str] = typer.Option(None, "--dataset", help="a dataset folder of any registered reader, a plugin's too (the reader is detected, or named with --reader)"),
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
    reader, given_root = given[0]
    flag = "--dataset" if dataset is not None else f"--{reader}"
    if given_root.lower().startswith("file://"):
        given_root = given_root[len("file://"):]
    root_url = given_root.rstrip("/") if "://" in given_root else None
    # a root on an object store is read from this machine's mirror, the one the run then brings up to date
    root = _mirror(flag, root_url) if root_url else Path(given_root)
    if not reader:
        reader = guarded(verbose, lambda: get_reader(reader_name).name if reader_name else detect_reader(root))

    def absolute(p: Path | None) -> Path | None:
        return None if p is None else p.expanduser().resolve()

    cap = Capture(reader=reader, root=absolute(root), styles=absolute(styles), sequences=list(sequence),  # type: ignore[arg-type]
                  ply=absolute(ply), ply_format=ply_format, transforms=absolute(transforms),  # type: ignore[arg-type]
                  flag=flag, root_url=root_url)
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


def _mirror(flag: str, url: str) -> Path:
    """This machine's copy of a dataset root on an object store (one-line errors name the URL)."""
    from fpgs_flow.data.dataset_spec import mirrored_root
    from fpgs_flow.engine.objectstore import StoreError
    from fpgs_flow.engine.write_paths import remote_workspace

    try:
        remote_workspace(url)  # the schemes a workspace may be on, a bucket named
        return mirrored_root(url)
    except ValueError as exc:
        fail(f"{flag} {exc}")
    except StoreError as exc:  # it names the URL
        fail(f"{flag}: {exc}")


def register(app: typer.Typer) -> None:
    app.command("init")(init_cmd)
