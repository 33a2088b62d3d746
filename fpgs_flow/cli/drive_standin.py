"""``fpgs-flow synth surfels --dataset DRIVE``: the surfel stand-in for a
GPU-trained 4D drive (:mod:`fpgs_flow.samples.drive_surfels`), written in the
4D scene format, and its held-out PSNR over all pixels and inside the moving
boxes (:func:`fpgs_flow.dynamic.metrics.evaluate_4d`)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any, Callable, Optional

import typer

Progress = Callable[[float, str], None]


def drive_standin(dataset: Path, out: Path, max_views: Optional[int], psnr: bool,
                  progress: Progress, frames: Optional[str] = None) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Read the drive through the kitti360 reader (the cameras, split and
    boxes a pipeline's ingest gives; ``frames`` START:END the reader's frame
    range, as a manifest's ``frames:``), place and write its surfels; with
    ``psnr`` also render its test views. Returns (facts, scores or None)."""
    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.samples.drive_surfels import write_drive_surfels

    facts_file = dataset / "drive.json"
    try:
        info = json.loads(facts_file.read_text())
    except (OSError, ValueError) as exc:
        raise UserInputError(f"{facts_file}: not a synthetic drive's facts ({exc})") from None
    with tempfile.TemporaryDirectory(prefix="drive_manifest_") as tmp:
        m = ingest_sequences(dataset, [info["sequence"]], Path(tmp) / "manifest", test_every=int(info.get("test_every", 8)),
                             memo=False, **({"frames": frames} if frames else {}))
        facts = write_drive_surfels(m, out, progress=progress, max_views=max_views)
        return facts, (_scores(out, m, progress) if psnr else None)


def _scores(ply: Path, manifest: Any, progress: Progress) -> dict[str, Any]:
    import time

    import torch

    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.metrics import evaluate_4d
    from fpgs_flow.gaussians.importers import import_scene
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.recon.views import load_views

    seq = manifest.sequences[0]
    with tempfile.TemporaryDirectory(prefix="drive_store_") as tmp:
        g = GaussianTensors.from_store(import_scene(ply, Path(tmp) / "store").store)  # what import_scene reads
    tracks = BoxTracks.from_objects(manifest.objects, seq, manifest.frames)
    views = load_views(manifest.path, "test", seq)
    progress(0.0, f"rendering {len(views)} test views")
    t0 = time.perf_counter()
    with torch.no_grad():
        ev = evaluate_4d(g, tracks, views)
    return {"psnr": ev["psnr"], "psnr_dynamic": ev["psnr_dynamic"], "views": len(views),
            "dynamic_fraction": ev["dynamic_fraction"], "render_seconds": time.perf_counter() - t0}


def report(out: Path, facts: dict[str, Any], scores: dict[str, Any] | None) -> None:
    typer.echo(f"{out}: {facts['gaussians']} surfels ({facts['static']} static, {facts['instance_gaussians']} on "
               f"{facts['instances']} moving cars in their box frames); {facts['seconds']:.1f} s")
    if scores is not None:
        dyn = "n/a" if scores["psnr_dynamic"] is None else f"{scores['psnr_dynamic']:.2f} dB"
        typer.echo(f"held-out PSNR {scores['psnr']:.2f} dB over {scores['views']} test views, inside the moving "
                   f"boxes {dyn} ({100 * scores['dynamic_fraction']:.1f}% of the pixels); "
                   f"render {scores['render_seconds']:.1f} s")
