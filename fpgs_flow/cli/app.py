"""Main typer app: the engine commands live here; the commands of each area
(data, gaussians, semantics, style) are registered from the sibling modules.
Heavy imports happen inside the commands so that the CLI starts fast."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import typer

from fpgs_flow import allocator

from . import data, gaussians, init, semantics, style, view
from .error_boundary import USER_ERRORS, OneLineUsageGroup, fail, guarded, last_resort

# A command's docstring is its help: one line per paragraph, since typer's command list keeps a
# docstring's own line breaks and rich would show them mid-sentence (tests/cli/test_cli_help.py).
app = typer.Typer(
    cls=OneLineUsageGroup,  # a bad option value is one line, not typer's usage box
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="fpgs-flow: large-scale and 4D scenes as 3D Gaussians, stylised photorealistically and feed-forward.",
)

PIPELINE_ARG = typer.Argument(Path("pipeline.yaml"), help="the pipeline file")
VERBOSE = typer.Option(False, "--verbose", "-v", help="show tracebacks")
# the execution options run, resume and batch-stylize share
WORKERS = typer.Option(None, "--workers", "-w", help="start a dask LocalCluster of N worker processes (0: in this process)")
SCHEDULER = typer.Option(None, "--scheduler", help="address of an existing dask.distributed scheduler, e.g. tcp://HOST:8786")
RETRIES = typer.Option(None, "--retries", help="retries of a failed task")
PROGRESS = typer.Option(True, "--progress/--no-progress")
WORKSPACE = typer.Option(None, "--workspace", help="a folder or object-store URL (s3://bucket/prefix) in place of the pipeline's workspace:")


# the one error boundary of the CLI lives in .errors; re-exported for old imports
__all__ = ["app", "fail", "guarded", "main"]


def _load(pipeline: Path, styles: str | list[str] | None = None, prepare: bool = False, reporter=None,
          workspace: str | None = None):
    """The pipeline; with ``prepare`` (the commands that write), a dataset
    that must be made first is made, by its own cached stages."""
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.prepare import load_prepared

    overrides = {"style": styles} if styles is not None else None  # --styles replaces the style dimension
    if prepare:
        return load_prepared(pipeline, overrides, reporter=reporter, workspace=workspace)
    return load_pipeline(pipeline, overrides, workspace)


def _run(pipeline: Path, *, workers, scheduler, force, retries, dry_run, progress, verbose, mode, styles=None,
         workspace=None):
    from fpgs_flow.engine.execute import check_run_options, run_pipeline
    from fpgs_flow.os_failures import writing  # a full disk's write errors name no file: name the workspace

    from .progress import RichReporter

    t0 = time.time()

    def go():
        check_run_options(workers, retries, scheduler)  # before loading: a synthetic dataset may be generated
        if dry_run:  # planning writes nothing
            p = _load(pipeline, styles, workspace=workspace)
        else:  # a dataset that must be made first: its own stages run first, with their own bars
            with RichReporter(enabled=progress, dry_run=False) as rep:
                p = _load(pipeline, styles, prepare=True, reporter=rep, workspace=workspace)
        with RichReporter(enabled=progress, dry_run=dry_run) as rep, writing(p.workspace):
            res = run_pipeline(
                p, workers=workers, address=scheduler, retries=retries, force=force,
                dry_run=dry_run, reporter=rep, mode=mode,
            )
        return p, res

    p, res = guarded(verbose, go)
    wall = time.time() - t0
    counts = res.counts
    if dry_run:
        n_run = counts.get("would run", 0)
        typer.echo(f"plan: {n_run} task(s) would run, {counts.get('cached', 0)} cached", err=True)
        for stage_name, why in res.waiting.items():
            typer.echo(f"  {stage_name}[*]: {why}", err=True)
        return
    summary = ", ".join(f"{counts.get(k, 0)} {k}" for k in ("executed", "cached", "failed", "skipped"))
    record = (p.remote or p.workspace) / "runs" / f"{res.run_id}.json"
    if res.record_error:  # a full disk: the run ended all the same; readers count its unfinished tasks as failed
        typer.echo(f"run {res.run_id}: {summary} ({wall:.1f} s); record not saved: {res.record_error}", err=True)
    else:
        typer.echo(f"run {res.run_id}: {summary} ({wall:.1f} s); record: {record}", err=True)
    if res.aborted:  # the cluster was lost: one line, not one per unfinished task
        typer.echo(f"  stopped: {res.aborted}", err=True)
    for task_id, err in res.errors.items():
        if res.statuses.get(task_id) == "failed" and err != res.aborted:
            typer.echo(f"  failed {task_id}: {err.splitlines()[0] if err else ''}", err=True)
    for stage_name, why in res.waiting.items():
        typer.echo(f"  not run {stage_name}[*]: {why}", err=True)
    if not res.ok:
        typer.echo("  fix the cause, then `fpgs-flow resume` re-runs only what failed or is missing", err=True)
        raise typer.Exit(1)
    return p, res


@app.command()
def run(
    pipeline: Path = PIPELINE_ARG,
    workers: int = WORKERS,
    scheduler: str = SCHEDULER,
    force: list[str] = typer.Option([], "--force", help="re-execute this stage even when cached (repeatable)"),
    retries: int = RETRIES,
    dry_run: bool = typer.Option(False, "--dry-run", help="show what would run and why, run nothing"),
    progress: bool = PROGRESS,
    workspace: str = WORKSPACE,
    verbose: bool = VERBOSE,
) -> None:
    """Run a pipeline; cached stage partitions are not executed again."""
    _run(pipeline, workers=workers, scheduler=scheduler, force=force, retries=retries, dry_run=dry_run,
         progress=progress, verbose=verbose, mode="run", workspace=workspace)


@app.command()
def resume(
    pipeline: Path = PIPELINE_ARG,
    workers: int = WORKERS,
    scheduler: str = SCHEDULER,
    retries: int = RETRIES,
    progress: bool = PROGRESS,
    workspace: str = WORKSPACE,
    verbose: bool = VERBOSE,
) -> None:
    """Build only what is failed, missing, stale or corrupt (every cached artifact is verified first)."""
    _run(pipeline, workers=workers, scheduler=scheduler, force=[], retries=retries, dry_run=False,
         progress=progress, verbose=verbose, mode="resume", workspace=workspace)


@app.command()
def plan(pipeline: Path = PIPELINE_ARG, workspace: str = WORKSPACE, verbose: bool = VERBOSE) -> None:
    """What `run` would execute and why (new, params changed, input changed, code version changed, upstream changed)."""
    _run(pipeline, workers=None, scheduler=None, force=[], retries=None, dry_run=True,
         progress=True, verbose=verbose, mode="plan", workspace=workspace)


@app.command("batch-stylize")
def batch_stylize(
    pipeline: Path = PIPELINE_ARG,
    styles: list[str] = typer.Option([], "--styles", help="a styles folder, or reference images/globs (one style each); default: the pipeline's styles"),
    workers: int = WORKERS,
    scheduler: str = SCHEDULER,
    retries: int = RETRIES,
    progress: bool = PROGRESS,
    verbose: bool = VERBOSE,
) -> None:
    """Every sequence x every style: stylised stores, .ply files and renders, each cached per (sequence, style); a new style runs only its own tasks."""
    override: str | list[str] | None = None
    if len(styles) == 1 and Path(styles[0]).is_dir():
        override = str(Path(styles[0]).resolve())
    elif styles:
        override = list(styles)
    p, res = _run(pipeline, workers=workers, scheduler=scheduler, force=[], retries=retries, dry_run=False,
                  progress=progress, verbose=verbose, mode="batch-stylize", styles=override)
    style_stages = {s.name for s in p.stages if "style" in s.dims}
    for task_id, state in sorted(res.statuses.items()):
        if task_id.split("[", 1)[0] in style_stages and state in ("executed", "cached"):
            typer.echo(f"{task_id:56s} {state:8s} {res.artifacts[task_id]}")


@app.command()
def status(
    pipeline: Path = PIPELINE_ARG,
    as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
    workspace: str = WORKSPACE,
    verbose: bool = VERBOSE,
) -> None:
    """Stage x partition table: done / cached / failed / missing, with timings."""
    from fpgs_flow.engine.workspace_contents import pipeline_status

    rows = guarded(verbose, lambda: pipeline_status(_load(pipeline, workspace=workspace)))
    if as_json:
        typer.echo(json.dumps([r.as_dict() for r in rows], indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    colours = {"done": "green", "cached": "cyan", "failed": "red", "missing": "yellow", "waiting": "magenta"}
    table = Table(title=f"{pipeline}")
    moved = any(r.transfer for r in rows)  # an object-store workspace: the bytes each task moved
    for col in ("stage", "partition", "state", "seconds", "peak MB", *(("up MB", "down MB") if moved else ()), "detail"):
        table.add_column(col)
    for r in rows:
        secs = f"{r.seconds:.2f}" if r.seconds is not None else ""
        peak = f"{r.peak_rss_bytes / 1e6:.0f}" if r.peak_rss_bytes is not None else ""  # the task's process, sampled
        mb = [f"{(r.transfer or {}).get(k, 0) / 1e6:.2f}" if r.transfer else "" for k in ("uploaded_bytes", "downloaded_bytes")]
        table.add_row(r.stage, r.partition, f"[{colours[r.state]}]{r.state}[/]", secs, peak, *(mb if moved else ()),
                      r.detail)
    Console().print(table)


@app.command()
def verify(pipeline: Path = PIPELINE_ARG, workspace: str = WORKSPACE, verbose: bool = VERBOSE) -> None:
    """Re-hash the pipeline's cached artifacts and compare with the digests recorded when they were built; one line per corrupt artifact naming its folder and the first file that differs. Exit code 1 when any is corrupt (`fpgs-flow resume` rebuilds them). Writes nothing."""
    from fpgs_flow.engine.verify import verify_pipeline

    report = guarded(verbose, lambda: verify_pipeline(_load(pipeline, workspace=workspace)))
    for c in report.corrupt:
        typer.echo(f"corrupt {c.task_id}: {c.folder}: {c.problem}")
    for stage_name in report.waiting:
        typer.echo(f"  not checked {stage_name}[*]: its partitions are known once its upstream has run", err=True)
    typer.echo(
        f"verify: {report.checked} artifact(s) checked, {len(report.corrupt)} corrupt, {report.not_built} not built",
        err=True,
    )
    if report.corrupt:
        typer.echo("  `fpgs-flow resume` rebuilds the corrupt artifacts", err=True)
        raise typer.Exit(1)


@app.command()
def clean(
    pipeline: Path = PIPELINE_ARG,
    all_: bool = typer.Option(False, "--all", help="delete every artifact, not only unused ones"),
    workspace: str = WORKSPACE,
    verbose: bool = VERBOSE,
) -> None:
    """Delete artifacts the pipeline no longer uses (or all with --all); only in a workspace that carries fpgs-flow's marker."""
    from fpgs_flow.engine.lock import WorkspaceLock
    from fpgs_flow.engine.workspace_contents import CleanResult, clean_workspace, require_marked_workspace

    def go():
        p = _load(pipeline, workspace=workspace)
        if p.remote is not None:  # the marker is checked, and the lock taken, on the store
            from fpgs_flow.engine.remote_lock import RemoteWorkspaceLock

            with RemoteWorkspaceLock(p.remote):
                return clean_workspace(p, everything=all_)
        if not p.workspace.is_dir():
            return CleanResult()
        require_marked_workspace(p.workspace)  # before the lock: it writes .lock into the folder
        with WorkspaceLock(p.workspace):
            return clean_workspace(p, everything=all_)

    res = guarded(verbose, go)
    typer.echo(f"removed {res.removed} artifact folder(s)", err=True)
    if res.inputs_removed:
        typer.echo(f"removed {res.inputs_removed} shipped input file(s) from the store", err=True)
    shown = 20  # a user's tree under artifacts/ may be large: its first entries are enough to find it
    for path, why in res.kept[:shown]:
        typer.echo(f"  kept {path}: {why}", err=True)
    if len(res.kept) > shown:
        typer.echo(f"  kept {len(res.kept) - shown} more entries that fpgs-flow did not write", err=True)


@app.command("stages")
def list_stages() -> None:
    """List the registered stage types with their partitionings and version."""
    from fpgs_flow.engine.discovery import load_stage_types

    for name, st in sorted(load_stage_types().items()):
        first = st.doc.splitlines()[0] if st.doc else ""
        typer.echo(f"{name:22s} v{st.version:5s} [{', '.join(st.partitionings)}]  {first}")


for _area in (data, gaussians, init, semantics, style, view):
    _area.register(app)


def main() -> None:
    allocator.apply()  # before any large array: docs/engine.md "Memory allocator"
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except USER_ERRORS as exc:  # escaped a command's own boundary; other exceptions are bugs: traceback
        code = last_resort(exc)
        if code is None:
            raise
        sys.exit(code)
