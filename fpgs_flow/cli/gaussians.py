"""Command-line commands of the gaussians area (registered on the main app):
``import-ply``, ``export`` and ``render``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, NoReturn, Optional

import typer

from .error_boundary import USER_ERRORS, fail, guard, report_error

from .outputs import OVERWRITE, check_entries, check_files, check_folder, foreign_zarr_file, replace_with

if TYPE_CHECKING:
    from fpgs_flow.gaussians.importers import ImportResult
    from fpgs_flow.gaussians.registration import RegistrationResult


def _fail(msg: str) -> NoReturn:
    fail(msg, code=1)


def import_ply_cmd(
    ply: Path = typer.Argument(..., help="3DGS .ply file (INRIA / gsplat / splatfacto layout)"),
    out: Path = typer.Option(..., "--out", help="Gaussian store (zarr folder) to create; an existing store is replaced"),
    source: str = typer.Option("inria", "--from", help="who trained it: inria | gsplat | nerfstudio"),
    transforms: Optional[Path] = typer.Option(None, "--transforms", help="nerfstudio: the dataparser_transforms.json of the run (maps its frame back to the dataset's)"),
    applied: Optional[Path] = typer.Option(None, "--applied-transform", help="nerfstudio on a COLMAP dataset: the transforms.json whose applied_transform to undo too"),
    manifest: Optional[Path] = typer.Option(None, "--manifest", help="ingest manifest folder: check that the scene lines up with its training views"),
    views: int = typer.Option(4, "--registration-views", min=1, max=64, help="training views rendered for the check (with --manifest)"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Import a 3DGS .ply trained elsewhere into a Gaussian store (in the dataset's frame)."""
    from fpgs_flow.gaussians.importers import FORMATS
    from fpgs_flow.gaussians.store import is_gaussian_store

    if source not in FORMATS:
        fail(f"--from: {source!r} is not one of {', '.join(FORMATS)}")
    check_folder(out, overwrite, is_gaussian_store, "a Gaussian store")
    foreign = None if overwrite or not out.is_dir() else foreign_zarr_file(out)
    if foreign is not None:  # replacing the store would delete it
        fail(f"{out} holds {foreign}, which fpgs-flow did not write; refusing to replace the store (--overwrite forces it)")
    try:  # written beside OUT and swapped in: a bad or refused .ply leaves OUT as it was
        result, check = replace_with(out, lambda tmp: _import_checked(ply, tmp, source, transforms, applied, manifest, views))
    except USER_ERRORS as exc:
        report_error(exc, code=1, path=out)
    for w in result.warnings:
        typer.echo(f"warning: {w}", err=True)
    rotated = ", SH rotated" if result.sh_rotated else ""
    four_d = "" if result.instance_ids is None else f", 4D: {len(result.instance_ids)} instances in box-local coordinates"
    typer.echo(f"imported {result.n} Gaussians (SH degree {result.sh_degree}{rotated}{four_d}) into {out}")
    if check is not None:
        typer.echo(f"registration: PSNR {check.pooled_psnr:.2f} dB over {len(check.frames)} training views "
                   f"(their flat mean colour: {check.pooled_flat_psnr:.2f} dB)")


def _import_checked(ply: Path, out: Path, source: str, transforms: Optional[Path], applied: Optional[Path],
                    manifest: Optional[Path], views: int) -> tuple[ImportResult, RegistrationResult | None]:
    """Import into ``out``; with a manifest, refuse (UserInputError) a scene
    that does not line up with its training views."""
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.importers import import_scene

    result = import_scene(ply, out, source, transforms, applied)
    if manifest is None:
        return result, None
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.gaussians.registration import check_registration, refusal
    from fpgs_flow.gaussians.tensors import GaussianTensors

    check = check_registration(GaussianTensors.from_store(result.store), load_manifest(manifest), views)
    if not check.ok:
        import shutil

        shutil.rmtree(out, ignore_errors=True)  # a refused scene is not left behind as a store
        raise UserInputError(refusal(check, ply.name, source, transforms is not None))
    return result, check


def _local_store(text: str) -> Path:
    """The store to open: a folder as given, or an object-store artifact's
    store fetched once into this machine's cache (credentials from the
    store's usual environment)."""
    from fpgs_flow.engine.objectstore import Location, is_url

    if not is_url(text):
        return Path(text)
    from fpgs_flow.engine.remote_artifacts import local_copy
    from fpgs_flow.engine.write_paths import client_folder

    head = text.rpartition("/artifacts/")[0] or text
    return local_copy(Location(text), client_folder(Location(head)) / "mirror")


def export_cmd(
    store: str = typer.Argument(..., help="Gaussian store (zarr folder), or its URL in an object-store workspace (s3://.../artifacts/STAGE/PARTITION/KEY/store)"),
    ply: Optional[Path] = typer.Option(None, "--ply", help="write an INRIA-layout .ply here"),
    splat: Optional[Path] = typer.Option(None, "--splat", help="write a .splat (antimatter15 / gsplat) here"),
    spz: Optional[Path] = typer.Option(None, "--spz", help="write a Niantic .spz here: about 10x smaller than the .ply and keeps the SH"),
    spz_version: int = typer.Option(3, "--spz-version", min=2, max=3, help="spz version to write: 3 keeps rotations finer than 2"),
    lod: Optional[Path] = typer.Option(None, "--lod", help="write streamed levels of detail into this folder: lod-meta.json and compressed .ply files, as the PlayCanvas engine / SuperSplat viewer stream them"),
    lod_levels: int = typer.Option(4, "--lod-levels", min=1, max=12, help="--lod: levels, each keeping the more important half of the one before"),
    no_normals: bool = typer.Option(False, "--no-normals", help="omit nx ny nz (as gsplat's exporter)"),
    instances: Optional[bool] = typer.Option(None, "--instances/--no-instances", help="--ply: the 4D scene format, with an int instance_id property (default: when the store holds instance Gaussians, as reconstruct_4d's)"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Export a Gaussian store as .ply, .splat, .spz and/or streamed LOD levels (a 4D store as the 4D scene .ply)."""
    from fpgs_flow.dynamic.scene_ply import store_instance_ids
    from fpgs_flow.gaussians.lod import export_lod, is_lod_folder
    from fpgs_flow.gaussians.ply import export_ply, export_splat
    from fpgs_flow.gaussians.spz import export_spz
    from fpgs_flow.gaussians.store import GaussianStore

    if ply is None and splat is None and spz is None and lod is None:
        _fail("nothing to do: give --ply, --splat, --spz and/or --lod")
    check_files([ply, splat, spz], overwrite)
    if lod is not None:
        check_folder(lod, overwrite, is_lod_folder, "an LOD folder (lod-meta.json)")
    try:
        s = GaussianStore.open(_local_store(store))
        ids = store_instance_ids(s)
    except USER_ERRORS as exc:
        report_error(exc, code=1)
    with_ids = bool(ids) if instances is None else instances
    if ids and (splat is not None or spz is not None or lod is not None or not with_ids):
        typer.echo(f"warning: {store}: {len(ids)} instances are in box-local coordinates, which a file without "
                   "instance_id places near the origin (render_frames' scene.ply places them at one frame)", err=True)
    if ply is not None:
        with guard(*USER_ERRORS, code=1, path=ply):  # a store with NaN rows is refused as the importer would
            replace_with(ply, lambda tmp: export_ply(s, tmp, normals=not no_normals, instance_ids=with_ids))
        four_d = f" (4D: instance_id, {len(ids)} instances)" if with_ids else ""
        typer.echo(f"wrote {s.n} Gaussians to {ply}{four_d}")
    if splat is not None:
        with guard(code=1, path=splat):
            replace_with(splat, lambda tmp: export_splat(s, tmp))
        typer.echo(f"wrote {s.n} Gaussians to {splat}")
    if spz is not None:
        with guard(*USER_ERRORS, code=1, path=spz):
            result = replace_with(spz, lambda tmp: export_spz(s, tmp, version=spz_version))
        for name, rows in result.clamped.items():
            typer.echo(f"warning: {spz}: {name} of {rows} Gaussians clamped to the range a .spz holds", err=True)
        typer.echo(f"wrote {s.n} Gaussians to {spz} (version {result.version}, SH degree {result.sh_degree}, "
                   f"{result.fractional_bits} fractional bits)")
    if lod is not None:
        with guard(*USER_ERRORS, code=1, path=lod):
            levels = replace_with(lod, lambda tmp: export_lod(s, tmp, levels=lod_levels))
        typer.echo(f"wrote {len(levels.counts)} levels ({', '.join(map(str, levels.counts))} Gaussians) in "
                   f"{len(levels.files)} files and {levels.leaves} leaves to {lod / 'lod-meta.json'}")


def render_cmd(
    scene: Path = typer.Option(..., "--scene", help="Gaussian store (zarr folder)"),
    manifest: Path = typer.Option(..., "--manifest", help="ingest manifest folder (frames.parquet)"),
    frames: Optional[str] = typer.Option(None, "--frames", help="comma-separated frame ids, 'train', 'test' or 'all' (default test)"),
    out: Path = typer.Option(..., "--out", help="folder for the PNGs"),
    scale: float = typer.Option(1.0, "--scale", min=1e-3, max=4.0, help="resolution scale"),
    backend: str = typer.Option("auto", "--backend", help="auto | cpu | torch | gsplat"),
    depth: bool = typer.Option(False, "--depth", help="also write 16-bit depth PNGs (millimetres)"),
    boxes: Optional[Path] = typer.Option(None, "--boxes", help="4D: boxes.json of reconstruct_4d; --frames are then frame indices (all | A:B[:STEP] | 4,5.5)"),
    times: Optional[str] = typer.Option(None, "--times", help="4D: capture times in seconds instead of --frames, e.g. 0.5,1.25"),
    camera: str = typer.Option("00", "--camera", help="4D: which camera of the sequence"),
    video: Optional[Path] = typer.Option(None, "--video", help="4D: also write an mp4 of the frames"),
    fps: float = typer.Option(10.0, "--fps", min=1e-3, max=1000.0),
    overwrite: bool = OVERWRITE,
) -> None:
    """Render a store from manifest cameras into PNG files; with --boxes, a 4D scene at any frame index or timestamp (static + moving instances)."""
    if boxes is not None:
        # the 4D renderer writes frame_* files (and the video): existing ones are replaced only when asked
        check_files([video], overwrite)
        check_entries(out, sorted(p.name for p in out.glob("frame_*")) if out.is_dir() else [], overwrite)
        _render_4d(scene, manifest, boxes, frames, times, camera, out, scale, backend, depth, video, fps)
        return
    import cv2
    import numpy as np
    import pyarrow.parquet as pq
    import torch

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors

    frames_file = manifest / "frames.parquet"
    if not frames_file.is_file():
        _fail(f"{frames_file}: not found")
    rows = pq.read_table(frames_file).to_pylist()
    sel = frames or "test"
    if sel in ("train", "test"):
        rows = [r for r in rows if r["split"] == sel]
    elif sel != "all":
        wanted = [f.strip() for f in sel.split(",") if f.strip()]
        by_id = {r["frame_id"]: r for r in rows}
        unknown = [f for f in wanted if f not in by_id]
        if unknown:
            _fail(f"{frames_file}: unknown frame id(s) {', '.join(unknown[:5])}")
        rows = [by_id[f] for f in wanted]
    if not rows:
        _fail(f"no frames selected by --frames {sel}")
    stems = [Path(str(r["frame_id"])).stem for r in rows]
    check_entries(out, [f"{n}{suffix}" for n in stems for suffix in ((".png", "_depth.png") if depth else (".png",))], overwrite)
    try:
        g = GaussianTensors.from_store(scene)
    except USER_ERRORS as exc:
        report_error(exc, code=1)
    device = "cuda" if backend in ("auto", "gsplat") and torch.cuda.is_available() else "cpu"
    g = g.to(device)
    with guard(code=1, path=out):
        out.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        for i, r in enumerate(rows):
            cam = Camera.from_row(r)
            if scale != 1.0:
                cam = cam.scaled(scale)
            res = render(g, cam, backend=backend)
            rgb = (res.rgb.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
            name = Path(str(r["frame_id"])).stem
            _imwrite(out / f"{name}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if depth:
                d = np.clip(res.depth.cpu().numpy() * 1000.0, 0, 65535).astype(np.uint16)
                _imwrite(out / f"{name}_depth.png", d)
            typer.echo(f"[{i + 1}/{len(rows)}] {out / (name + '.png')}")


def _imwrite(path: Path, img) -> None:
    """cv2.imwrite, which reports a failed write only by returning False."""
    import cv2

    from fpgs_flow.os_failures import unwritable_message

    if not cv2.imwrite(str(path), img):
        _fail(unwritable_message(path))


def _render_4d(scene: Path, manifest: Path, boxes: Path, frames: Optional[str], times: Optional[str], camera: str,
               out: Path, scale: float, backend: str, depth: bool, video: Optional[Path], fps: float) -> None:
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks, parse_frame_selection
    from fpgs_flow.dynamic.render import render_sequence, write_video
    from fpgs_flow.gaussians.tensors import GaussianTensors

    try:
        tracks = BoxTracks.load(boxes)
        m = load_manifest(manifest)
        rows = [r for r in m.frame_rows() if tracks.sequence is None or r["sequence"] == tracks.sequence]
        cam_frames = [int(r["frame_index"]) for r in rows if str(r["camera"]) == camera]
        if not cam_frames:
            _fail(f"{manifest}: no frames of camera {camera!r} in sequence {tracks.sequence}")
        if times is not None:
            sel = [tracks.frame_at_time(_seconds(t)) for t in times.split(",") if t.strip()]
        else:
            sel = parse_frame_selection(frames or "all", cam_frames)
        g = GaussianTensors.from_store(scene)
        pngs = render_sequence(g, tracks, rows, sel, out, camera=camera, scale=scale, depth=depth, backend=backend,
                               progress=lambda f, msg: typer.echo(msg))
        if video is not None:
            write_video(pngs, video, fps)
            typer.echo(f"wrote {video}")
    except USER_ERRORS as exc:
        report_error(exc, code=1, path=out)


def _seconds(text: str) -> float:
    """One value of --times."""
    from fpgs_flow.errors import UserInputError

    try:
        return float(text)
    except ValueError:
        raise UserInputError(f"--times: {text.strip()!r} is not a time in seconds (e.g. 0.5,1.25)") from None


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main `fpgs-flow` app."""
    app.command("import-ply")(import_ply_cmd)
    app.command("export")(export_cmd)
    app.command("render")(render_cmd)
