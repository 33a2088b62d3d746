"""Stage ``import_scene``: a scene trained elsewhere (INRIA / gsplat /
nerfstudio .ply, the dataset manifest's ``scene:`` block) as the pipeline's
Gaussian store, in the dataset's frame, checked against its cameras.

Input ``manifest`` (ingest): the cameras and images of the registration
check. Output ``store``: a Gaussian store like reconstruct's or merge's, so
``lift``, ``stylize`` and ``render`` take it. The .ply and the transforms
file are external inputs (content-hashed into the key).

A 4D scene (a .ply with an ``instance_id`` property, the format of
:mod:`fpgs_flow.dynamic.scene_ply`) gives what ``reconstruct_4d`` gives: the
store with its instance ids and ``boxes.json``, the tracks of the manifest's
3D boxes (of the task's ``sequence``, or of the manifest's only one), so
``render_frames`` and ``augment_frames`` take it in its place. An instance id
without a track is the task's one-line error. The registration check then
renders the static Gaussians only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Mapping

from fpgs_flow.engine import Output, StageContext, StageError, StageParams, stage
from fpgs_flow.params import RGB, float_field, int_field


class ImportSceneParams(StageParams):
    #: inria | gsplat | nerfstudio; null: the dataset manifest's scene.format
    format: Literal["inria", "gsplat", "nerfstudio"] | None = None
    #: training views rendered for the registration check (0: no check)
    registration_views: int = int_field(4, ge=0, le=64)
    #: the scene must beat the views' flat mean colour by this many dB of
    #: PSNR (see fpgs_flow.gaussians.registration for why)
    min_gain_db: float = float_field(0.5, ge=-20.0, le=60.0)
    #: optional absolute PSNR floor (dB) of the check
    min_psnr: float | None = float_field(None, ge=0.0, le=100.0)
    #: longer image side of the check's renders (pixels)
    registration_max_side: int = int_field(320, ge=16, le=16384)
    #: background of the check's renders (the one the scene was trained with)
    background: RGB = (0.0, 0.0, 0.0)
    backend: str = "auto"


def _scene(dataset: Mapping[str, Any] | None) -> dict[str, Any] | None:
    scene = (dataset or {}).get("scene")
    return dict(scene) if isinstance(scene, Mapping) and scene.get("ply") else None


def _scene_files(params: ImportSceneParams, dataset: Mapping[str, Any] | None,
                 partition: Mapping[str, str]) -> list[Path]:
    scene = _scene(dataset)
    if scene is None:
        return []
    files = [Path(scene["ply"])] + ([Path(scene["transforms"])] if scene.get("transforms") else [])
    return [f for f in files if f.is_file()]  # a missing one is the task's one-line error


# version 2: 4D scenes (instance_id), with the optional boxes.json
@stage("import_scene", version="2", params=ImportSceneParams, inputs={"manifest": "manifest"},
       outputs={"store": "gaussians", "registration.json": "json", "boxes.json": Output("boxes", optional=True)},
       partitioning=("none", "sequence"), external_inputs=_scene_files)
def import_scene(ctx: StageContext[ImportSceneParams]) -> None:
    """Import the dataset's trained scene, map it into the dataset frame, check it lines up."""
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.importers import import_scene as run_import

    p = ctx.params
    scene = _scene_block(ctx)
    fmt = p.format or scene.get("format") or "inria"
    ply, transforms = Path(scene["ply"]), scene.get("transforms")
    ctx.progress(0.0, f"importing {ply.name}")
    try:
        result = run_import(ply, ctx.output("store"), fmt, transforms)
    except (UserInputError, FileNotFoundError, OSError) as exc:
        raise StageError(f"import_scene: {str(exc).splitlines()[0]}") from None
    for w in result.warnings:
        ctx.log.warning(f"import_scene: {w}")
    if result.instance_ids is not None:
        _save_tracks(ctx, ply.name, result.instance_ids)
    report: dict[str, Any] = {"format": fmt, "source": ply.name, "transforms": Path(transforms).name if transforms else None,
                              "n_gaussians": result.n, "sh_degree": result.sh_degree, "sh_rotated": result.sh_rotated,
                              "instances": result.instance_ids, "registration": None}
    check = None
    if p.registration_views > 0:
        ctx.progress(0.5, f"checking the registration on {p.registration_views} training views")
        check = _check(ctx, p, result.store)
        report["registration"] = check.to_dict()
    ctx.save("registration.json", report)
    reg = report["registration"] or {}
    ctx.record(format=fmt, source=ply.name, transforms=report["transforms"], n_gaussians=result.n,
               instances=None if result.instance_ids is None else len(result.instance_ids),
               sh_degree=result.sh_degree, sh_rotated=result.sh_rotated,
               registration_psnr=reg.get("psnr"), registration_pooled_psnr=reg.get("pooled_psnr"),
               registration_flat_psnr=reg.get("pooled_flat_psnr"))
    if check is not None and not check.ok:
        from fpgs_flow.gaussians.registration import refusal

        raise StageError(f"import_scene: {refusal(check, ply.name, fmt, transforms is not None)}")
    ctx.progress(1.0, f"imported {result.n} Gaussians (SH degree {result.sh_degree})")


def _scene_block(ctx: StageContext) -> dict[str, Any]:
    scene = _scene(ctx.dataset)
    if scene is None:
        where = (ctx.dataset or {}).get("spec_path", "the pipeline's dataset")
        raise StageError(f"import_scene: {Path(str(where)).name} has no scene: block "
                         "(scene: {ply: trained.ply, format: inria|gsplat|nerfstudio, transforms: ...})")
    return scene


def _save_tracks(ctx: StageContext, ply_name: str, instance_ids: list[int]) -> None:
    """boxes.json of a 4D scene: the manifest's tracks of the task's sequence,
    checked to hold every instance of the .ply."""
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.scene_ply import check_instances
    from fpgs_flow.errors import UserInputError

    try:
        m = ctx.load_one("manifest")
        sequence = ctx.partition.get("sequence")
        if sequence is None:
            seqs = m.sequences or sorted({r["sequence"] for r in m.frame_rows()})
            if len(seqs) != 1:
                raise UserInputError(f"{m.path} holds sequences {seqs}: a 4D scene is one sequence's; "
                                     "use partition: sequence")
            sequence = seqs[0]
        tracks = BoxTracks.from_objects(m.objects, sequence, m.frames)
        check_instances(ply_name, instance_ids, tracks)
    except (UserInputError, FileNotFoundError) as exc:
        raise StageError(f"import_scene: {str(exc).splitlines()[0]}") from None
    tracks.save(ctx.output("boxes.json"))


def _check(ctx: StageContext, p: ImportSceneParams, store: Any) -> Any:
    """The registration check against the ingest manifest's training views."""
    import torch

    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.registration import check_registration
    from fpgs_flow.gaussians.tensors import GaussianTensors

    try:
        manifest = ctx.load_one("manifest")
        device = "cuda" if p.backend in ("auto", "gsplat") and torch.cuda.is_available() else "cpu"
        g = GaussianTensors.from_store(store, device=device)
        return check_registration(g, manifest, p.registration_views, min_gain_db=p.min_gain_db, min_psnr=p.min_psnr,
                                  background=p.background, max_side=p.registration_max_side, backend=p.backend)
    except (UserInputError, FileNotFoundError) as exc:
        raise StageError(f"import_scene: {str(exc).splitlines()[0]}") from None
