"""Lifting benchmark on the synthetic city: ``average`` vs ``distill`` side by side.

Pipeline measured (library calls, as the stages run them): labels-encoder
features of every frame -> scene autoencoder (held-out cosine on the test
split) -> Gaussians -> latents lifted from the training views by both methods
-> each Gaussian's decoded 384-d feature matched to the class keys.

The Gaussians are NOT a reconstruction: they are surfels placed from the
city's ground-truth depth maps (every ``stride``-th pixel of each training
view, back-projected, flat along the depth-map normal, overlapping so
surfaces are opaque, coloured from the image), so each Gaussian's true class
is the label of the pixel it came from.

Prints one JSON object. Example:
    .venv/bin/python benchmarks/bench_lifting.py --city /tmp/fpgs_city_small \
        --manifest /tmp/fpgs_city_small_manifest --distill tuned:0.05:zeros:600,paper:0.0025:randn:600
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _normals_cam(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Per-pixel camera-space unit normals from a z-depth map (central differences)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    p = np.stack([(u + 0.5 - cx) / fx * depth, (v + 0.5 - cy) / fy * depth, depth], -1)
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dv[1:-1] = p[2:] - p[:-2]
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return n


def gaussians_from_depth(frames, stride: int, opacity: float = 0.8, seed: int = 0, max_depth: float = 100.0,
                         scale: float = 0.35, flat: bool = False):
    """Surfels from every ``stride``-th pixel with depth > 0 of the given frames:
    flat discs along the depth-map normal, sized to overlap their neighbours so
    surfaces are opaque (as a reconstruction's are). Pixels farther than
    ``max_depth`` (the ground plane runs to the horizon) are skipped: their
    footprints would be tens of metres wide."""
    import cv2

    from fpgs_flow.gaussians.store import SH_C0, GaussianTensors

    rng = np.random.default_rng(seed)
    means, scales, quats, cols, labels, interior = [], [], [], [], [], []
    for fr in frames:
        row = fr.row
        depth = np.load(Path(fr.image_path).parents[1] / row["depth_path"]).astype(np.float64)
        lab = cv2.imread(str(fr.semantic_path), cv2.IMREAD_UNCHANGED)
        img = cv2.cvtColor(cv2.imread(str(fr.image_path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
        normals = _normals_cam(depth, row["fx"], row["fy"], row["cx"], row["cy"])
        k = np.ones((stride | 1, stride | 1), np.uint8)  # label constant over the sample's footprint
        same = cv2.erode(lab, k) == cv2.dilate(lab, k)
        oy, ox = rng.integers(0, stride, 2)
        v, u = np.mgrid[oy : depth.shape[0] : stride, ox : depth.shape[1] : stride]
        z = depth[v, u]
        ok = (z > 0) & (z < max_depth)
        v, u, z = v[ok], u[ok], z[ok]
        xc = np.stack([(u + 0.5 - row["cx"]) / row["fx"] * z, (v + 0.5 - row["cy"]) / row["fy"] * z, z], 1)
        c2w = np.asarray(row["cam_to_world"], np.float64).reshape(4, 4)
        means.append(xc @ c2w[:3, :3].T + c2w[:3, 3])
        n_cam = normals[v, u]
        ray = xc / np.linalg.norm(xc, axis=1, keepdims=True)
        cos = np.clip(np.abs((n_cam * ray).sum(1)), 0.3, 1.0) if flat else 1.0  # slanted: larger footprint
        s_t = scale * stride * z / row["fx"] / cos
        scales.append(np.stack([s_t, s_t, (0.05 if flat else 1.0) * s_t], 1))
        if not flat:
            n_cam = np.tile([0.0, 0.0, 1.0], (len(z), 1)) @ c2w[:3, :3]  # world +Z: identity rotation
        n_w = n_cam @ c2w[:3, :3].T
        n_w[n_w[:, 2] < 0] *= -1  # discs are symmetric: keep n_z >= 0 for the rotation below
        q = np.stack([1 + n_w[:, 2], -n_w[:, 1], n_w[:, 0], np.zeros(len(n_w))], 1)  # rotates +Z onto n
        quats.append(q / np.linalg.norm(q, axis=1, keepdims=True))
        cols.append(img[v, u])
        labels.append(lab[v, u])
        interior.append(same[v, u])
    means = np.concatenate(means).astype(np.float32)
    n = len(means)
    g = GaussianTensors(
        means=torch.from_numpy(means),
        quats=torch.from_numpy(np.concatenate(quats).astype(np.float32)),
        log_scales=torch.from_numpy(np.log(np.concatenate(scales)).astype(np.float32)),
        opacity_logits=torch.full((n,), float(np.log(opacity / (1 - opacity)))),
        sh=torch.from_numpy(((np.concatenate(cols) - 0.5) / SH_C0).astype(np.float32))[:, None, :],
    )
    return g, np.concatenate(labels).astype(np.int64), np.concatenate(interior)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--city", type=Path, default=Path("/tmp/fpgs_city_small"))
    ap.add_argument("--manifest", type=Path, default=Path("/tmp/fpgs_city_small_manifest"))
    ap.add_argument("--size", default="small", help="city size to generate when --city does not exist")
    ap.add_argument("--stride", type=int, default=8)
    ap.add_argument("--max-side", type=int, default=192)
    ap.add_argument("--scale", type=float, default=0.35, help="Gaussian sigma as a fraction of the sample spacing")
    ap.add_argument("--opacity", type=float, default=0.8)
    ap.add_argument("--distill", default="tuned:0.05:zeros:600,paper:0.0025:randn:600",
                    help="comma-separated name:lr:init:iterations distill runs")
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ae-steps", type=int, default=200, help="autoencoder min_steps")
    ap.add_argument("--ae-pixels", type=int, default=1024, help="autoencoder pixels per step")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="reuse features.zarr and autoencoder.pt found in --workdir")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from fpgs_flow.semantics.autoencoder import (AETrainConfig, evaluate_autoencoder, load_autoencoder,
                                                 save_autoencoder, train_autoencoder)
    from fpgs_flow.semantics.features import FeatureStore, extract_features, read_manifest_frames
    from fpgs_flow.semantics.labels import LabelsEncoder, class_keys
    from fpgs_flow.semantics.lifting import class_accuracy, classify, decode_latents, lift_average, lift_distill
    from fpgs_flow.semantics.views import EncodedViews

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_lifting_"))
    work.mkdir(parents=True, exist_ok=True)
    if not args.city.exists():
        from fpgs_flow.data.synth.city import generate_city

        generate_city(args.city, size=args.size, seed=0)
    if not (args.manifest / "frames.parquet").exists():
        from fpgs_flow.data.ingest import ingest

        ingest("colmap", args.city, args.manifest)

    out: dict = {"benchmark": "lifting", "encoder": "labels", "city": str(args.city), "threads": args.threads,
                 "gaussians_from": "ground-truth depth maps (not a reconstruction)"}
    frames = read_manifest_frames(args.manifest)
    t = time.perf_counter()
    if args.reuse and (work / "features.zarr").exists():
        fstore = FeatureStore.open(work / "features.zarr")
        out["features_reused"] = True
    else:
        fstore = extract_features(LabelsEncoder(), frames, work / "features.zarr", max_side=args.max_side)
    out["features_seconds"] = round(time.perf_counter() - t, 3)
    out["feature_map"] = [fstore.height, fstore.width, fstore.dim]
    train_idx = [i for i, s in enumerate(fstore.splits) if s == "train"]
    test_idx = [i for i, s in enumerate(fstore.splits) if s == "test"]

    t = time.perf_counter()
    if args.reuse and (work / "autoencoder.pt").exists():
        model = load_autoencoder(work / "autoencoder.pt")
        out["autoencoder"] = {"reused": str(work / "autoencoder.pt"),
                              "heldout": evaluate_autoencoder(model, fstore, test_idx)}
    else:
        log("features done; training autoencoder")
        ae = train_autoencoder(fstore, train_idx, AETrainConfig(min_steps=args.ae_steps, max_pixels_per_step=args.ae_pixels,
                                                                crops_per_frame=2),
                               progress=lambda f, m: log(m) if int(f * 1000) % 100 == 0 else None)
        out["autoencoder"] = {"train_seconds": round(time.perf_counter() - t, 3), "steps": ae.steps, "epochs": ae.epochs,
                              "heldout": evaluate_autoencoder(ae.model, fstore, test_idx)}
        model = ae.model.eval()
        save_autoencoder(model, work / "autoencoder.pt", extra={"encoder": fstore.encoder})

    train_frames = [f for f in frames if f.row["split"] == "train"]
    g, truth, interior = gaussians_from_depth(train_frames, args.stride, opacity=args.opacity, scale=args.scale)
    # class keys: every label id present in any label map (sky included)
    import cv2

    present = set()
    for f in frames:
        present |= {int(x) for x in np.unique(cv2.imread(str(f.semantic_path), cv2.IMREAD_UNCHANGED))}
    ids = sorted(present)
    keys = torch.from_numpy(class_keys(ids))
    truth_idx = np.searchsorted(ids, truth)  # truth labels are a subset of ids
    opacity = torch.sigmoid(g.opacity_logits).numpy()
    out["gaussians"] = g.n
    out["gaussian_proxy"] = {"stride": args.stride, "scale_x_spacing": args.scale, "opacity": args.opacity,
                             "isotropic": True, "interior_fraction": float(interior.mean())}
    out["class_ids"] = ids

    log(f"autoencoder done {out['autoencoder']}; {g.n} Gaussians; encoding views")
    views = EncodedViews(fstore, [f.row for f in train_frames], model)
    out["views"] = len(views)

    def accuracy(latents: torch.Tensor, seen: np.ndarray | None = None) -> dict:
        pred = classify(decode_latents(model.decode, latents), keys).numpy()
        r = {"all": class_accuracy(pred, truth_idx, opacity),
             "interior": class_accuracy(pred, truth_idx, opacity * interior)}
        if seen is not None:
            r["seen"] = class_accuracy(pred, truth_idx, opacity * seen)
        return r

    # warm the renderer (numba compile) outside the timings
    lift_average(g, _first(views))

    log("lifting: average")
    t = time.perf_counter()
    avg = lift_average(g, views)
    avg_s = time.perf_counter() - t
    seen = (avg.weight > 0).numpy().astype(np.float64)
    out["average"] = {"seconds": round(avg_s, 3), "passes": len(views), "seen_fraction": float(seen.mean()),
                      "accuracy": accuracy(avg.latents, seen)}
    out["latent_abs_mean"] = float(avg.latents[avg.weight > 0].abs().mean())
    log(f"average {out['average']} latent |z| mean {out['latent_abs_mean']:.3f}")

    out["distill"] = {}
    for spec in args.distill.split(","):
        name, lr, init, iters = spec.split(":")
        lr, iters = float(lr), int(iters)
        curve: list[dict] = []
        eval_time = [0.0]
        t_d = time.perf_counter()

        def cb(it: int, lat: torch.Tensor) -> None:
            if it % args.eval_every == 0 or it == iters:
                t0 = time.perf_counter()
                acc = accuracy(lat, seen)
                eval_time[0] += time.perf_counter() - t0
                curve.append({"iteration": it, "elapsed_s": round(time.perf_counter() - t_d - eval_time[0], 3),
                              "accuracy": acc})
                log(f"distill {name} {curve[-1]}")

        log(f"distill {name}: lr {lr} init {init} {iters} iterations")
        dist = lift_distill(g, views, iterations=iters, lr=lr, init=init, callback=cb)
        dist_s = time.perf_counter() - t_d - eval_time[0]
        match = next((c for c in curve if c["accuracy"]["all"] >= out["average"]["accuracy"]["all"]), None)
        out["distill"][name] = {"seconds": round(dist_s, 3), "iterations": iters, "lr": lr, "init": init,
                                "final_l1": dist.final_loss, "accuracy": accuracy(dist.latents, seen),
                                "speedup_average_vs_distill": round(dist_s / avg_s, 2),
                                "time_to_match_average_s": match["elapsed_s"] if match else None,
                                "curve": curve}
    json.dump(out, sys.stdout, indent=2)
    print()


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _first(views):
    from fpgs_flow.semantics.lifting import ListViews

    cam, z = views[0]
    return ListViews([cam], [z])


if __name__ == "__main__":
    main()
