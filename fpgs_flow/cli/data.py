"""Command-line commands of the data area (registered on the main app):
``fpgs-flow ingest READER`` (one command per registered reader:
colmap, kitti360, nerfstudio and plugins') and ``fpgs-flow synth city|drive|surfels``."""

from __future__ import annotations

import inspect
import shutil
import time
from pathlib import Path
from types import UnionType
from typing import Any, Callable, NoReturn, Optional, Union, get_args, get_origin

import typer
from pydantic.fields import FieldInfo

from .outputs import OVERWRITE, check_folder, has_json, replace_with

from .error_boundary import USER_ERRORS, report_error

ingest_app = typer.Typer(no_args_is_help=True, help="Read a dataset into a parquet manifest folder.")
synth_app = typer.Typer(no_args_is_help=True, help="Generate a synthetic dataset in a real on-disk format.")

SIZE_HELP = "tiny (tests), small (demo / reconstruction), medium (benchmarks)"
DRIVE_SIZE_HELP = SIZE_HELP + ", long (1,000 frames over 1.2 km with 3 turns), long_tiny (its CI stand-in)"
SEED = typer.Option(0, min=0, max=2**32 - 1, help="Random seed; same seed, same dataset.")
CITY_SIZE_HELP = SIZE_HELP + ", large (city scale: 624 views, 248 m town)"


def _fail(e: Exception, path: Path | None = None) -> NoReturn:
    report_error(e, code=1, path=path)  # the CLI's one boundary; `path` is the folder being written


def _progress() -> tuple[Callable[[float, str], None], Callable[[], None]]:
    """A live bar on a terminal; timed plain lines on stderr otherwise (a log)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .progress import ProgressLines

    console = Console(stderr=True)
    if not console.is_terminal:
        lines = ProgressLines(lambda text: typer.echo(text, err=True))
        return (lambda f, msg: lines.update("", f, msg)), (lambda: None)
    prog = Progress(BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), TextColumn("{task.description}"),
                    transient=True, console=console)
    task = prog.add_task("", total=1.0)
    prog.start()

    def update(f: float, msg: str) -> None:
        prog.update(task, completed=f, description=msg)

    return update, prog.stop


def _summary(m, seconds: float) -> None:
    info = m.info
    skipped = ", ".join(f"{k}: {v}" for k, v in info.get("skipped", {}).items() if v) or "none"
    splits = m.frames.column("split").to_pylist()
    typer.echo(
        f"{m.path}: {m.n_frames} frames ({splits.count('train')} train, {splits.count('test')} test), "
        f"{m.objects.num_rows if m.objects is not None else 0} object rows, {m.points.num_rows if m.points is not None else 0} points; "
        f"skipped {skipped}; images decoded {info.get('images_decoded', 0)}, reused {info.get('images_reused', 0)}; {seconds:.1f} s"
    )


def _run_ingest(reader: str, root: Path, out: Path, overwrite: bool = False, **opts: Any) -> None:
    from fpgs_flow.data.ingest import ingest

    # an earlier manifest is updated in place; a folder of other files is not written into
    check_folder(out, overwrite, has_json("dataset.json", "schema_version"), "an fpgs-flow manifest")
    made = not out.exists()  # a refused ingest removes what it began, so the corrected command may write there
    update, stop = _progress()
    t0 = time.perf_counter()
    try:
        m = ingest(reader, root, out, progress=update, **opts)
    except BaseException as e:
        stop()
        if made:
            shutil.rmtree(out, ignore_errors=True)
        if isinstance(e, USER_ERRORS):
            _fail(e, out)
        raise
    stop()
    _summary(m, time.perf_counter() - t0)


def _cli_option(name: str, info: FieldInfo, required: bool) -> tuple[Any, Any]:
    """(annotation, typer option) of a reader option field: ``--field-name``
    (or the field's ``flag``), its description as help; lists are given
    comma-separated, and the reader's options model parses every value."""
    from .modeloptions import field_help, option_name

    flag = (info.json_schema_extra or {}).get("flag") if isinstance(info.json_schema_extra, dict) else None
    flag = str(flag or option_name(name))
    default = info.get_default(call_default_factory=True)
    if required:  # a per-sequence reader's --sequence, repeatable
        return list[str], typer.Option(..., flag, help=info.description)
    kind = info.annotation
    if get_origin(kind) in (Union, UnionType):  # X | None: X
        kinds = [a for a in get_args(kind) if a is not type(None)]
        kind = kinds[0] if len(kinds) == 1 else str
    bounds: dict[str, Any] = {}
    if kind in (int, float):
        for meta in info.metadata:
            bounds.update({k: v for k, v in (("min", getattr(meta, "ge", None)), ("max", getattr(meta, "le", None))) if v is not None})
    elif kind is bool:
        return bool, typer.Option(default, f"{flag}/--no-{flag[2:]}", help=info.description)
    elif get_origin(kind) in (list, tuple):
        kind, default = str, ",".join(str(x) for x in default) if default is not None else None
    elif kind is not Path:
        kind = str
    return Optional[kind], typer.Option(default, flag, help=field_help(info) if not bounds else info.description, **bounds)


def ingest_command(reader: Any) -> Callable[..., None]:
    """The ``fpgs-flow ingest NAME ROOT --out DIR`` command of a registered
    reader, with one option per field of its options model."""
    from fpgs_flow.data.readers import CACHE_OPTION

    fields = reader.options.model_fields
    kw = inspect.Parameter.KEYWORD_ONLY
    params = [inspect.Parameter("root", kw, annotation=Path, default=typer.Argument(..., help=reader.root_help)),
              inspect.Parameter("out", kw, annotation=Path, default=typer.Option(..., "--out", help="Manifest folder to write."))]
    for name, info in fields.items():
        annotation, default = _cli_option(name, info, reader.per_sequence and name == "sequence")
        params.append(inspect.Parameter(f"option_{name}", kw, annotation=annotation, default=default))
    params.append(inspect.Parameter("overwrite", kw, annotation=bool, default=OVERWRITE))

    def command(**given: Any) -> None:
        root, out, overwrite = given.pop("root"), given.pop("out"), given.pop("overwrite")
        values = {name: given[f"option_{name}"] for name in fields if given[f"option_{name}"] is not None}
        if reader.per_sequence:
            values["sequences"] = list(values.pop("sequence"))
        if CACHE_OPTION in fields and CACHE_OPTION not in values:
            values[CACHE_OPTION] = out / "undistorted"  # inside the manifest folder, not beside the dataset
        _run_ingest(reader.name, root, out, overwrite, **values)

    setattr(command, "__signature__", inspect.Signature(params))  # what typer reads the options from
    command.__name__ = f"ingest_{reader.name}"
    command.__doc__ = reader.summary
    return command


def _add_ingest_commands() -> None:
    """One ``ingest`` subcommand per registered reader (the built-ins, then
    the ``fpgs_flow.readers`` entry points')."""
    from fpgs_flow.data.readers import load_readers

    have = {c.name for c in ingest_app.registered_commands}
    for name, reader in sorted(load_readers().items()):
        if name not in have:
            ingest_app.command(name, help=reader.summary)(ingest_command(reader))


def _run_synth(kind: str, out: Path, size: str, seed: int, overwrite: bool = False) -> None:
    facts = "scene.json" if kind == "city" else "drive.json"  # written last by the generator
    check_folder(out, overwrite, has_json(facts, "generator"), f"a synthetic {kind} dataset")
    update, stop = _progress()
    t0 = time.perf_counter()
    try:
        if kind == "city":
            from fpgs_flow.samples.city import generate_city

            # written beside OUT and renamed at the end: a failure (a full disk) leaves no partial dataset
            r = replace_with(out, lambda tmp: generate_city(tmp, size, seed, progress=update))
            what = f"{len(r.cameras)} views ({len(r.test_names)} test), {len(r.points_xyz)} points3D, styles {', '.join(r.styles)}"
        else:
            from fpgs_flow.samples.drive import generate_drive

            r = replace_with(out, lambda tmp: generate_drive(tmp, size, seed, progress=update))
            what = f"sequence {r.sequence}, {len(r.frames)} posed frames x {len(r.cameras)} cameras, {len(r.boxes)} box elements"
    except USER_ERRORS as e:
        stop()
        _fail(e, out)
    stop()
    typer.echo(f"{out}: synthetic {kind} ({size}, seed {seed}): {what}; {time.perf_counter() - t0:.1f} s")


@synth_app.command("city")
def synth_city(
    out: Path = typer.Option(..., "--out", help="Dataset folder to write (COLMAP layout)."),
    size: str = typer.Option("small", help=CITY_SIZE_HELP),
    seed: int = SEED,
    overwrite: bool = OVERWRITE,
) -> None:
    """Procedural town as a COLMAP dataset with labels, depth and style references."""
    _run_synth("city", out, size, seed, overwrite)


@synth_app.command("drive")
def synth_drive(
    out: Path = typer.Option(..., "--out", help="Dataset folder to write (KITTI-360 layout)."),
    size: str = typer.Option("small", help=DRIVE_SIZE_HELP),
    seed: int = SEED,
    overwrite: bool = OVERWRITE,
) -> None:
    """Stereo drive with moving cars in the KITTI-360 layout."""
    _run_synth("drive", out, size, seed, overwrite)


@synth_app.command("surfels")
def synth_surfels(
    dataset: Path = typer.Option(..., "--dataset", help="A synthetic city folder (`fpgs-flow synth city`)."),
    out: Path = typer.Option(..., "--out", help="INRIA .ply file to write."),
    gaussians: Optional[int] = typer.Option(None, "--gaussians", min=1, max=10**9,
                                            help="Target Gaussian count (met within 10%)."),
    max_views: Optional[int] = typer.Option(None, "--max-views", min=1, max=1_000_000, help="Use at most this many training views."),
    fit_epochs: int = typer.Option(0, "--fit-epochs", min=0, max=1000,
                                   help="Then fit the discs to every training view for this many epochs (0: placed only)."),
    fit_lr_scale: float = typer.Option(1.0, "--fit-lr-scale", min=0.01, max=100.0,
                                       help="Every learning rate of the fit times this (default: 3DGS's rates)."),
    anneal_epochs: int = typer.Option(0, "--fit-anneal-epochs", min=0, max=1000,
                                      help="The last this many of the --fit-epochs at the --fit-anneal-lr-scale."),
    anneal_lr_scale: float = typer.Option(1.0, "--fit-anneal-lr-scale", min=0.01, max=100.0,
                                          help="Every learning rate of the anneal epochs times this."),
    start_epoch: int = typer.Option(0, "--fit-start-epoch", min=0, max=1000,
                                    help="With --from: that scene is this fit after this many epochs (0, or the "
                                         "start of the anneal); the fit resumes there."),
    start: Optional[Path] = typer.Option(None, "--from", help="Fit this surfel .ply further instead of placing discs "
                                                              "(with --fit-epochs, without --gaussians)."),
    psnr: bool = typer.Option(False, "--psnr", help="Also render the test views and report the held-out PSNR."),
    frames: Optional[str] = typer.Option(None, "--frames", help="A drive's frame range START:END (inclusive; default: all)."),
    overwrite: bool = OVERWRITE,
) -> None:
    """Surfel Gaussians from the true depth, colour and normals of a synthetic city or drive: a trained-scene stand-in.

    A drive's moving cars are placed in their box frames and written as a 4D scene .ply."""
    from .outputs import check_files

    if (dataset / "drive.json").is_file():
        return _drive_surfels(dataset, out, gaussians, max_views, fit_epochs, start, psnr, overwrite, frames)
    if frames is not None:
        raise typer.BadParameter("a frame range is a drive's (a folder with drive.json)", param_hint="--frames")
    if start is None and gaussians is None:
        raise typer.BadParameter("give the target count (or --from a scene to fit further)", param_hint="--gaussians")
    if start is not None and (gaussians is not None or max_views is not None or fit_epochs < 1):
        raise typer.BadParameter("fits a scene further: give --fit-epochs 1 or more, and no --gaussians or --max-views",
                                 param_hint="--from")
    if start is None and start_epoch:
        raise typer.BadParameter("resumes a fit: give --from the scene it resumes from", param_hint="--fit-start-epoch")
    check_files([out], overwrite)
    update, stop = _progress()
    try:
        from fpgs_flow.samples.surfel_fit import SurfelFit
        from fpgs_flow.samples.surfel_scene import fit_surfel_scene, heldout_psnr, write_surfel_scene

        fit = SurfelFit(epochs=fit_epochs, lr_scale=fit_lr_scale, anneal_epochs=anneal_epochs,
                        anneal_lr_scale=anneal_lr_scale)
        if start is not None:
            facts = replace_with(out, lambda p: fit_surfel_scene(dataset, start, p, fit, update, start_epoch))
        else:
            facts = replace_with(out, lambda p: write_surfel_scene(dataset, p, gaussians, max_views=max_views,
                                                                   progress=update, fit=fit))
        score = heldout_psnr(out, dataset, progress=update) if psnr else None
    except USER_ERRORS as e:
        stop()
        _fail(e, out)
    stop()
    if start is None:
        typer.echo(f"{out}: {facts['gaussians']} surfels (target {gaussians}, off {100 * facts['count_error']:.1f}%) from "
                   f"{facts['views_used']}/{facts['train_views']} training views, spacings {facts['levels_px']} px, "
                   f"colour tolerance {facts['color_tol']:.3f}; {facts['seconds']:.1f} s")
    else:
        typer.echo(f"{out}: {facts['gaussians']} surfels of {start}; {facts['seconds']:.1f} s")
    if "fit" in facts:
        f = facts["fit"]
        done = f"{f['epochs']} epochs" + (f" (resumed after {f['start_epoch']})" if f["start_epoch"] else "")
        typer.echo(f"fitted to the training views: {done}, {f['iterations']} steps in {f['seconds']:.1f} s; "
                   f"training PSNR per epoch {', '.join(f'{x:.2f}' for x in f['train_psnr_per_epoch'])} dB")
    if score is not None:
        typer.echo(f"held-out PSNR {score['mean_psnr']:.2f} dB over {len(score['views'])} test views "
                   f"(surface only {score['mean_surface_psnr']:.2f} dB); render {score['render_seconds']:.1f} s")


def _drive_surfels(dataset: Path, out: Path, gaussians: Optional[int], max_views: Optional[int], fit_epochs: int,
                   start: Optional[Path], psnr: bool, overwrite: bool, frames: Optional[str] = None) -> None:
    from .drive_standin import drive_standin, report
    from .outputs import check_files

    if gaussians is not None or fit_epochs or start is not None:
        raise typer.BadParameter("a drive's surfels are placed from every training view, not to a count or "
                                 "fitted: give --max-views (static views) and --psnr only", param_hint="--dataset")
    check_files([out], overwrite)
    update, stop = _progress()
    try:
        facts, scores = replace_with(out, lambda p: drive_standin(dataset, p, max_views, psnr, update, frames))
    except USER_ERRORS as e:
        stop()
        _fail(e, out)
    stop()
    report(out, facts, scores)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main `fpgs-flow` app."""
    _add_ingest_commands()
    app.add_typer(ingest_app, name="ingest")
    app.add_typer(synth_app, name="synth")
