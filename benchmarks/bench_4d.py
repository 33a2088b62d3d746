"""4D benchmark (issue 8 "Must show"), prints one JSON object.

  recon:        synthetic drive (small): held-out PSNR of the 4D model and PSNR
                inside the moving cars' boxes, versus a static-only model
                trained with the same iterations (reference in the same run).
  consistency:  warp error between consecutive rendered stylised frames
                (correspondences from the ORIGINAL renders' depth plus the
                instance transforms) for the 3D stylised scene versus
                stylising each rendered frame in 2D with the same MLP VGGNet,
                decoder and (global) style dictionary.
  batch:        batch-stylize a 2-sequence drive (tiny) x 3 styles with the semantic 4D
                pipeline_drive.yaml (labels encoder, short training), then add a
                4th style: the run record must show only 2 new stylize tasks.

  FPGS_FLOW_WEIGHTS=../shared/weights .venv/bin/python benchmarks/bench_4d.py \
      --work /tmp/bench4d --iterations 1500 [--parts recon,consistency,batch]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

SEQ = "2013_05_28_drive_0000_sync"


def _dataset(work: Path, size: str) -> tuple[Path, Path]:
    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.samples.drive import generate_drive

    from fpgs_flow.samples.drive import FORMAT_VERSION

    root, man = work / f"drive_{size}", work / f"drive_{size}_manifest"
    facts = root / "drive.json"
    if not facts.is_file() or json.loads(facts.read_text()).get("format_version") != FORMAT_VERSION:
        shutil.rmtree(root, ignore_errors=True)
        shutil.rmtree(man, ignore_errors=True)
        generate_drive(root, size, 0)
    if not (man / "frames.parquet").is_file():
        ingest_sequences(root, [SEQ], man)
    return root, man


def bench_recon(work: Path, iterations: int, reuse_4d: bool = False, dynamic_view_weight: float = 1.0,
                cube_margin: float | None = 0.0, world_units: bool = True,
                view_dependent_instances: bool = False, static_reference: bool = True) -> dict:
    import torch

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.metrics import evaluate_4d
    from fpgs_flow.dynamic.scene import build_dynamic_init, load_dynamic_points
    from fpgs_flow.dynamic.train import train_4d
    from fpgs_flow.recon.init import gaussians_from_points
    from fpgs_flow.recon.trainer import TrainConfig, train
    from fpgs_flow.recon.views import load_points, load_views, scene_extent

    _, man = _dataset(work, "small")
    m = load_manifest(man)
    tracks = BoxTracks.from_objects(m.objects, SEQ, m.frames)
    tr, te = load_views(man, "train", SEQ), load_views(man, "test", SEQ)
    _, extent = scene_extent([v.camera for v in tr])
    xyz, rgb = load_points(man, SEQ)
    cfg = TrainConfig(iterations=iterations, sh_degree=1, sh_increase_every=max(iterations // 3, 1),
                      densify_from=min(200, iterations // 4), densify_until=int(iterations * 0.7), densify_every=100,
                      opacity_reset_every=100_000, checkpoint_every=0)
    torch.set_num_threads(1)
    out: dict = {"iterations": iterations, "train_views": len(tr), "test_views": len(te),
                 "instances": tracks.instance_ids,
                 "options_4d": {"dynamic_view_weight": dynamic_view_weight, "cube_margin": cube_margin,
                                "world_units": world_units, "view_dependent_instances": view_dependent_instances}}
    t0 = time.perf_counter()
    if reuse_4d and (work / "model_4d").is_dir():  # evaluate the saved 4D model of an earlier run
        from fpgs_flow.gaussians.tensors import GaussianTensors

        g4, tracks_out = GaussianTensors.from_store(work / "model_4d"), BoxTracks.load(work / "model_4d_boxes.json")
        ev = evaluate_4d(g4, tracks_out, te)
        out["dynamic_4d"] = {"psnr_test": ev["psnr"], "psnr_in_moving_boxes": ev["psnr_dynamic"],
                             "n_gaussians": g4.n, "reused": str(work / "model_4d")}
    else:
        init, sources = build_dynamic_init(xyz, rgb, tracks, sh_degree=1, seed=0,
                                           dynamic_points=load_dynamic_points(man, SEQ))
        res, tracks_out, _ = train_4d(tr, init, tracks, cfg, extent, dynamic_view_weight=dynamic_view_weight,
                                      cube_margin=cube_margin, world_units=world_units,
                                      view_dependent_instances=view_dependent_instances)
        ev = evaluate_4d(res.gaussians, tracks_out, te)
        out["dynamic_4d"] = {"psnr_test": ev["psnr"], "psnr_in_moving_boxes": ev["psnr_dynamic"],
                             "n_gaussians": res.n_gaussians, "seconds": round(time.perf_counter() - t0, 1),
                             "init": sources}
        res.gaussians.to_store(work / "model_4d")
        tracks_out.save(work / "model_4d_boxes.json")
    if not static_reference:  # the static-only path does not depend on the 4D options
        out["targets"] = {"psnr_test>=25": ev["psnr"] >= 25, "psnr_boxes>=22": (ev["psnr_dynamic"] or 0) >= 22}
        out["dynamic_pixel_fraction_test"] = ev["dynamic_fraction"]
        return out
    t0 = time.perf_counter()
    res_s = train(tr, gaussians_from_points(xyz, rgb, sh_degree=1, seed=0), cfg, extent)
    ev_s = evaluate_4d(res_s.gaussians, tracks, te)
    out["static_only"] = {"psnr_test": ev_s["psnr"], "psnr_in_moving_boxes": ev_s["psnr_dynamic"],
                          "n_gaussians": res_s.n_gaussians, "seconds": round(time.perf_counter() - t0, 1)}
    out["dynamic_pixel_fraction_test"] = ev["dynamic_fraction"]
    out["targets"] = {"psnr_test>=25": ev["psnr"] >= 25, "psnr_boxes>=22": (ev["psnr_dynamic"] or 0) >= 22,
                      "static_lower_in_boxes": (ev_s["psnr_dynamic"] or 0) < (ev["psnr_dynamic"] or 0)}
    return out


def bench_consistency(work: Path, n_frames: int = 12, style: str = "sunset") -> dict:
    import torch

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.render import camera_at, render_at
    from fpgs_flow.dynamic.warp import dynamic_depth_correspondence, instance_map
    from fpgs_flow.evaluation.baseline2d import stylize_image_2d
    from fpgs_flow.evaluation.warp import warp_error
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.style.dictionary import global_dictionary
    from fpgs_flow.style.networks import list_images, load_style_nets, read_rgb, reference_encoder
    from fpgs_flow.style.dense import stylize_dense
    from fpgs_flow.style.options import StylizeOptions

    root, man = _dataset(work, "small")
    g = GaussianTensors.from_store(work / "model_4d")
    tracks = BoxTracks.load(work / "model_4d_boxes.json")
    rows = load_manifest(man).frame_rows()
    nets, _ = load_style_nets()
    enc, enc_name = reference_encoder(nets)
    refs = list_images(root / "styles" / style / "images")
    with torch.no_grad():
        dictionary = global_dictionary([read_rgb(p) for p in refs], enc, [str(p) for p in refs])
        opts = StylizeOptions(semantic=False)
        dc = stylize_dense(g.sh[:, 0], g.opacity_logits, None, dictionary, nets, None, opts)
    sh = g.sh.clone()
    sh[:, 0] = dc
    sh[:, 1:] = 0  # Lambertian renders, as the paper's consistency evaluation
    g_sty = GaussianTensors(g.means, g.quats, g.log_scales, g.opacity_logits, sh, instance_ids=g.instance_ids)
    frames = sorted({int(r["frame_index"]) for r in rows if r["camera"] == "00"})[:n_frames]
    orig, sty3d, sty2d = [], [], []
    for f in frames:
        cam = camera_at(rows, f, "00")
        o = render_at(g, tracks, cam, f, sh_degree=0)
        s = render_at(g_sty, tracks, cam, f, sh_degree=0)
        o.inst = instance_map(g, cam, o.transforms)
        orig.append(o)
        sty3d.append(s.rgb)
        sty2d.append(stylize_image_2d(o.rgb, dictionary, nets, mask=o.alpha > 0.5, options=opts))
    e3, e2, valid, e3_dyn, e2_dyn = [], [], [], [], []
    eo_dyn, contrast = [], []  # the unstylised renders' own error there, and each image's contrast
    for a, b in zip(range(len(frames) - 1), range(1, len(frames))):
        t, s_ = orig[b], orig[a]
        corr = dynamic_depth_correspondence(t.camera, t.depth, t.inst, t.transforms, s_.camera, s_.depth,
                                            s_.transforms, alpha_t=t.alpha, alpha_s=s_.alpha)
        e3.append(warp_error(sty3d[b], sty3d[a], corr))
        e2.append(warp_error(sty2d[b], sty2d[a], corr))
        valid.append(corr.valid_fraction)
        dyn = corr.valid & (t.inst >= 0)
        if dyn.sum() > 20:
            from fpgs_flow.evaluation.warp import Correspondence

            cd = Correspondence(corr.grid, dyn, corr.method)
            e3_dyn.append(warp_error(sty3d[b], sty3d[a], cd))
            e2_dyn.append(warp_error(sty2d[b], sty2d[a], cd))
            eo_dyn.append(warp_error(orig[b].rgb, orig[a].rgb, cd))
            on = torch.as_tensor(dyn)
            contrast.append([float(torch.as_tensor(x)[on].std(0).mean()) for x in (orig[b].rgb, sty3d[b], sty2d[b])])
    r = float(np.mean(e3) / np.mean(e2))
    return {"style": style, "style_encoder": enc_name, "frames": frames, "pairs": len(e3),
            "warp_error_3d": float(np.mean(e3)), "warp_error_2d_per_frame": float(np.mean(e2)), "ratio_3d_over_2d": r,
            "warp_error_3d_dynamic_pixels": float(np.mean(e3_dyn)) if e3_dyn else None,
            "warp_error_2d_dynamic_pixels": float(np.mean(e2_dyn)) if e2_dyn else None,
            # misregistration of the moving cars costs in proportion to their contrast
            "warp_error_original_dynamic_pixels": float(np.mean(eo_dyn)) if eo_dyn else None,
            "contrast_dynamic_pixels": dict(zip(("original", "3d", "2d"), np.mean(contrast, 0).round(4).tolist())) if contrast else None,
            "dynamic_pairs": len(e3_dyn), "valid_fraction_mean": float(np.mean(valid)), "target_ratio<=0.6": r <= 0.6}


def two_sequence_drive(work: Path) -> Path:
    """The tiny drive with its sequence also copied under a second name (the
    synthetic generator writes one sequence; the copy is a second, identical
    sequence for the batch bookkeeping)."""
    from fpgs_flow.samples.drive import generate_drive

    root = work / "drive2"
    if (root / "drive.json").is_file():
        return root
    generate_drive(root, "tiny", 0)
    other = "2013_05_28_drive_0002_sync"
    for sub in ("data_2d_raw", "data_poses", "data_2d_semantics/train", "data_3d_semantics/train", "depths"):
        shutil.copytree(root / sub / SEQ, root / sub / other)
    for split in ("train", "train_full"):
        shutil.copy(root / "data_3d_bboxes" / split / f"{SEQ}.xml", root / "data_3d_bboxes" / split / f"{other}.xml")
    return root


#: pipeline_drive.yaml with a short reconstruction and autoencoder for the tiny drive
SHORT_PARAMS = {
    "reconstruct": {"iterations": 60, "sh_degree": 0, "densify_from": 1000, "random_points_per_box": 300,
                    "checkpoint_every": 0},
    "autoencoder": {"epochs": 1, "min_steps": 60, "max_pixels_per_step": 2048},
}


def batch_pipeline() -> str:
    """The repository's pipeline_drive.yaml on the bench's dataset and styles,
    with the short parameters above (so the benchmark runs the documented
    stages, not a copy of them)."""
    import yaml

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "pipeline_drive.yaml").read_text())
    cfg.update(workspace="ws", dataset="drive2.yaml", styles="styles")
    cfg.pop("publish", None)
    for stage in cfg["stages"]:
        if stage["name"] in SHORT_PARAMS:
            stage["params"] = SHORT_PARAMS[stage["name"]]
    return yaml.safe_dump(cfg, sort_keys=False)



def bench_batch(work: Path) -> dict:
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    root = two_sequence_drive(work)
    bdir = work / "batch"
    shutil.rmtree(bdir, ignore_errors=True)
    (bdir / "styles").mkdir(parents=True)
    for s in ("sunset", "winter", "night"):  # reference photos and their label maps (labels encoder)
        for sub in ("images", "semantics"):
            shutil.copytree(root / "styles" / s / sub, bdir / "styles" / s / sub)
    (bdir / "drive2.yaml").write_text(f"name: drive2\nreader: kitti360\nroot: {root}\n"
                                      f"sequences: [{SEQ}, 2013_05_28_drive_0002_sync]\ntest_every: 4\n")
    (bdir / "pipeline.yaml").write_text(batch_pipeline())
    t0 = time.perf_counter()
    r1 = run_pipeline(load_pipeline(bdir / "pipeline.yaml"))
    t1 = time.perf_counter() - t0
    for sub in ("images", "semantics"):
        shutil.copytree(root / "styles" / "sunset" / sub, bdir / "styles" / "dusk" / sub)
    img = bdir / "styles" / "dusk" / "images" / "ref_00.png"
    import cv2

    cv2.imwrite(str(img), (cv2.imread(str(img)) * 0.6).astype(np.uint8))  # a different, 4th style
    t0 = time.perf_counter()
    r2 = run_pipeline(load_pipeline(bdir / "pipeline.yaml"))
    t2 = time.perf_counter() - t0
    executed = sorted(k for k, v in r2.statuses.items() if v == "executed")
    rec = sorted((bdir / "ws" / "runs").glob("*.json"))[-1]
    return {"first_run": {"ok": r1.ok, "counts": r1.counts, "seconds": round(t1, 1),
                          "stylize_executed": sum(1 for k, v in r1.statuses.items()
                                                  if k.startswith("stylize[") and v == "executed")},
            "after_4th_style": {"ok": r2.ok, "counts": r2.counts, "seconds": round(t2, 1), "executed": executed,
                                "record": str(rec)},
            "new_stylize_tasks": sum(1 for k in executed if k.startswith("stylize[")),
            "target_only_2_new_stylize": sum(1 for k in executed if k.startswith("stylize[")) == 2}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench4d"))
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--parts", default="recon,consistency,batch")
    ap.add_argument("--reuse-4d", action="store_true", help="evaluate the 4D model saved in --work instead of training it")
    ap.add_argument("--dynamic-view-weight", type=float, default=1.0,
                    help="4D: draw views with large moving boxes more often (0: every view once per epoch)")
    ap.add_argument("--cube-margin", type=float, default=0.0,
                    help="4D: instance means stay in the unit cube plus this margin (negative: unconstrained)")
    ap.add_argument("--box-units", action="store_true",
                    help="4D: densify / step instance Gaussians in box-local units (the old behaviour)")
    ap.add_argument("--no-static", action="store_true", help="recon: skip the static-only reference")
    ap.add_argument("--view-dependent-instances", action="store_true",
                    help="4D: instance Gaussians keep SH bands above DC (default: DC only)")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    parts = a.parts.split(",")
    if "recon" in parts:
        out["recon"] = bench_recon(a.work, a.iterations, reuse_4d=a.reuse_4d, dynamic_view_weight=a.dynamic_view_weight,
                                   cube_margin=None if a.cube_margin < 0 else a.cube_margin,
                                   world_units=not a.box_units, view_dependent_instances=a.view_dependent_instances,
                                   static_reference=not a.no_static)
    if "consistency" in parts:
        out["consistency"] = bench_consistency(a.work)
    if "batch" in parts:
        out["batch"] = bench_batch(a.work)
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
