"""Lifting benchmark on the synthetic city: ``average`` vs ``distill`` side by side.

Pipeline measured (library calls, as the stages run them): labels-encoder
features of every frame -> scene autoencoder (held-out cosine on the test
split) -> Gaussians -> latents lifted from the training views by both methods
-> each Gaussian's decoded 384-d feature matched to the class keys.

Two Gaussian scenes (``--scenes``), each with a ground-truth class per Gaussian:

- ``surfels``: flat discs placed from the city's ground-truth depth maps by an
  adaptive quadtree. A disc of spacing s px (8, 4, 2, 1) has sigma 0.5 s px in
  its source view, lies in the surface (depth-map normal; stretched along the
  foreshortened direction so it covers exactly the surface its pixels show)
  and is only placed where the label is constant over its +-2 sigma window;
  otherwise the cell is split. The 1-px discs that remain along class
  boundaries are "boundary" discs (label not constant over their 3x3
  window). Truth = label of the source pixel, which is then the label of the
  whole footprint (except for the boundary discs).
- ``recon``: a real 3DGS reconstruction of the city (``--recon-store``, or
  trained here with the ``reconstruct`` stage). Truth of a Gaussian = the
  majority label at its centre's projection over the views (train and test)
  where its depth agrees with the ground-truth depth map (relative
  ``--depth-tol``); a Gaussian that projects onto sky in every view that
  sees its centre is sky; any other Gaussian (floaters, Gaussians hidden
  inside surfaces) has no truth and is left out (its opacity share is
  reported).

For each scene: the ``one_hot_ceiling`` (``average`` lifting of the exact
per-pixel one-hot labels, no autoencoder: what the geometry itself allows),
``average`` (timed before and after the distill runs, the slower is used for
the ratio) and each ``--distill`` run, whose accuracy is evaluated every
``--eval-every`` iterations (evaluation time excluded): the ratio is distill's
time to reach ``average``'s accuracy (or, if it never does, to its best)
divided by ``average``'s time.

Prints one JSON object. Example:
    .venv/bin/python benchmarks/bench_lifting.py --city /tmp/fpgs_city_small \
        --manifest /tmp/fpgs_city_small_manifest --scenes surfels,recon --recon-store /tmp/bench_recon/run/store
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


# ------------------------------------------------------------------ surfels
# The adaptive surfels are library code (fpgs_flow/samples/surfels.py).
from fpgs_flow.samples.surfels import adaptive_surfels  # noqa: E402
from fpgs_flow.samples.surfels import load_frame as _load_frame  # noqa: E402


# ------------------------------------------------- truth of reconstructed Gaussians
def truth_from_ground_truth(means: np.ndarray, frames, sky_label: int, rel_tol: float = 0.03) -> dict:
    """Each Gaussian's class from the generator's label and depth maps (see the module docstring).

    Returns {"label": (N,) int (-1 = no truth), "votes": (N,) number of depth-agreeing views,
    "agreement": (N,) share of those votes that are the majority label, "sky": (N,) bool}."""
    n = len(means)
    counts: dict[int, np.ndarray] = {}
    in_view = np.zeros(n, np.int64)
    on_sky = np.zeros(n, np.int64)
    for fr in frames:
        depth, lab, _ = _load_frame(fr)
        row = fr.row
        h, w = depth.shape
        c2w = np.asarray(row["cam_to_world"], np.float64).reshape(4, 4)
        xc = (means - c2w[:3, 3]) @ c2w[:3, :3]
        z = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(row["fx"] * xc[:, 0] / z + row["cx"])
            v = np.floor(row["fy"] * xc[:, 1] / z + row["cy"])
        inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(inside)[0]
        ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
        d = depth[vi, ui]
        lb = lab[vi, ui].astype(np.int64)
        in_view[idx] += 1
        on_sky[idx[(d == 0) & (lb == sky_label)]] += 1
        agree = (d > 0) & (np.abs(z[idx] - d) < rel_tol * d)
        for c in np.unique(lb[agree]):
            sel = idx[agree & (lb == c)]
            counts.setdefault(int(c), np.zeros(n, np.int64))
            np.add.at(counts[int(c)], sel, 1)
    ids = sorted(counts)
    table = np.stack([counts[c] for c in ids], 1) if ids else np.zeros((n, 1), np.int64)
    votes = table.sum(1)
    best = table.argmax(1)
    label = np.where(votes > 0, np.asarray(ids or [-1])[best], -1)
    sky = (votes == 0) & (in_view > 0) & (on_sky == in_view)
    label = np.where(sky, sky_label, label)
    agreement = np.where(votes > 0, table.max(1) / np.maximum(votes, 1), np.where(sky, 1.0, 0.0))
    return {"label": label, "votes": votes, "agreement": agreement, "sky": sky}


def train_reconstruction(manifest: Path, out_dir: Path, iterations: int, budget_s: float) -> Path:
    """The ``reconstruct`` stage with bench_recon's city schedule; returns the store path."""
    import os
    import shutil

    from fpgs_flow.engine import StageContext
    from stages.reconstruct import ReconstructParams, reconstruct

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_recon import CITY_PARAMS

    shutil.rmtree(out_dir, ignore_errors=True)
    out_dir.mkdir(parents=True)
    params = ReconstructParams(**{**CITY_PARAMS, "iterations": iterations, "time_budget_s": budget_s})
    ctx = StageContext(stage_name="reconstruct", params=params, inputs={"manifest": manifest}, out_dir=out_dir,
                       partition={}, num_threads=os.cpu_count() or 1,
                       _progress=lambda f, m: log(m) if "00/" in m else None)
    reconstruct(ctx)
    return out_dir / "store"


# ------------------------------------------------------------------ measuring
def one_hot_views(frames, ids: list[int], size: tuple[int, int]):
    """Exact per-pixel one-hot label maps of the frames (no autoencoder), at the feature-map size."""
    import cv2

    from fpgs_flow.semantics.features import camera_at
    from fpgs_flow.semantics.lifting import ListViews

    lut = np.full(256, -1, np.int64)
    lut[ids] = np.arange(len(ids))
    cams, maps = [], []
    for fr in frames:
        lab = cv2.imread(str(fr.semantic_path), cv2.IMREAD_UNCHANGED)
        lab = cv2.resize(lab, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
        maps.append(np.eye(len(ids), dtype=np.float32)[lut[lab]])
        cams.append(camera_at(fr.row, size))
    return ListViews(cams, maps)


def run_scene(name: str, g, truth_idx: np.ndarray, weight: np.ndarray, subsets: dict[str, np.ndarray], views,
              onehot_views, model, keys, distill_specs: list[str], eval_every: int, stop_at_match: bool = False,
              average_subsets: tuple[int, ...] = ()) -> dict:
    """Both methods on one scene. ``weight``: opacity x has-truth; ``subsets``: extra 0/1 masks to report."""
    from fpgs_flow.semantics.lifting import (class_accuracy, classify, decode_latents, lift_average, lift_distill,
                                            views_subset)

    res: dict = {"gaussians": g.n, "truth_weight_share": float(weight.sum() / torch.sigmoid(g.opacity_logits).sum())}

    def accuracy(pred: np.ndarray) -> dict:
        r = {"all": class_accuracy(pred, truth_idx, weight)}
        for k, m in subsets.items():
            r[k] = class_accuracy(pred, truth_idx, weight * m)
        return r

    def acc_latents(lat: torch.Tensor) -> dict:
        return accuracy(classify(decode_latents(model.decode, lat), keys).numpy())

    log(f"{name}: {g.n} Gaussians; one-hot ceiling")
    lift_average(g, _first(views))  # warm the renderer (numba compile) outside the timings
    oh = lift_average(g, onehot_views)
    res["one_hot_ceiling"] = accuracy(oh.latents.argmax(-1).numpy())
    log(f"{name}: one-hot ceiling {res['one_hot_ceiling']}")

    def timed_average() -> tuple[float, object]:
        t = time.perf_counter()
        a = lift_average(g, views)
        return time.perf_counter() - t, a

    avg_s, avg = timed_average()
    seen = (avg.weight > 0).numpy().astype(np.float64)
    res["average"] = {"seconds": round(avg_s, 3), "passes": len(views),
                      "seen_share": float((weight * seen).sum() / weight.sum()), "accuracy": acc_latents(avg.latents)}
    target = res["average"]["accuracy"]["all"]
    log(f"{name}: average {res['average']}")

    res["distill"] = {}
    for spec in distill_specs:
        run_name, lr, init, iters, *extra = spec.split(":")
        lr, iters = float(lr), int(iters)
        kwargs = {}
        for kv in (extra[0].split("/") if extra else []):
            k, v = kv.split("=")
            kwargs[k] = type_of(v)
        stop_run = bool(kwargs.pop("stop", stop_at_match))  # per-run override of --stop-at-match
        curve: list[dict] = []
        eval_time = [0.0]
        t_d = time.perf_counter()

        def cb(it: int, lat: torch.Tensor) -> bool:
            if it % eval_every == 0 or it == iters:
                t0 = time.perf_counter()
                acc = acc_latents(lat)
                eval_time[0] += time.perf_counter() - t0
                curve.append({"iteration": it, "elapsed_s": round(time.perf_counter() - t_d - eval_time[0], 3),
                              "all": round(acc["all"], 5)})
                log(f"{name} distill {run_name} {curve[-1]}")
                return stop_run and acc["all"] >= target
            return False

        log(f"{name}: distill {run_name}: lr {lr} init {init} {iters} iterations {kwargs}")
        dist = lift_distill(g, views, iterations=iters, lr=lr, init=init, callback=cb, **kwargs)
        dist_s = time.perf_counter() - t_d - eval_time[0]
        match = next((c for c in curve if c["all"] >= target), None)
        best = max(curve, key=lambda c: c["all"])
        res["distill"][run_name] = {
            "seconds": round(dist_s, 3), "iterations": dist.iterations, "lr": lr, "init": init, "options": kwargs,
            "final_l1": dist.final_loss, "accuracy": acc_latents(dist.latents),
            "best": best, "reached_average": match is not None,
            "time_to_match_or_best_s": (match or best)["elapsed_s"], "curve": curve}

    avg2_s, _ = timed_average()
    res["average"]["seconds_after_distill"] = round(avg2_s, 3)
    slow = max(avg_s, avg2_s)
    for r in res["distill"].values():
        r["ratio_to_average"] = round(r["time_to_match_or_best_s"] / slow, 2)
        r["average_accuracy_ge_distill_best"] = target >= r["best"]["all"]
    # average over every k-th view only: its accuracy, time, and each distill run's time to that accuracy
    res["average_view_subsets"] = {}
    for k in average_subsets:
        if k <= 1:
            continue
        sub = views_subset(views, list(range(0, len(views), k)))
        t = time.perf_counter()
        a = lift_average(g, sub)
        sub_s = time.perf_counter() - t
        acc = acc_latents(a.latents)
        row = {"views": len(sub), "seconds": round(sub_s, 3), "accuracy": acc, "distill_time_to_match_s": {},
               "ratio": {}}
        for run_name, r in res["distill"].items():
            m = next((c for c in r["curve"] if c["all"] >= acc["all"]), None)
            row["distill_time_to_match_s"][run_name] = m["elapsed_s"] if m else None
            row["ratio"][run_name] = round(m["elapsed_s"] / sub_s, 2) if m else None
        res["average_view_subsets"][f"every_{k}"] = row
        log(f"{name}: average every {k}th view {row}")
    return res


def type_of(v: str):
    for t in (int, float):
        try:
            return t(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--city", type=Path, default=Path("/tmp/fpgs_city_small"))
    ap.add_argument("--manifest", type=Path, default=Path("/tmp/fpgs_city_small_manifest"))
    ap.add_argument("--size", default="small", help="city size to generate when --city does not exist")
    ap.add_argument("--scenes", default="surfels,recon", help="comma-separated: surfels, recon")
    ap.add_argument("--max-side", type=int, default=192)
    ap.add_argument("--levels", default="8,4,2", help="surfel spacings in px, coarse to fine")
    ap.add_argument("--source-every", type=int, default=2, help="surfels from every k-th training view")
    ap.add_argument("--scale", type=float, default=0.5, help="surfel sigma as a fraction of its spacing")
    ap.add_argument("--opacity", type=float, default=0.9)
    ap.add_argument("--recon-store", type=Path, default=None, help="trained store (default: train one into workdir)")
    ap.add_argument("--recon-iterations", type=int, default=1100)
    ap.add_argument("--depth-tol", type=float, default=0.03)
    ap.add_argument("--distill", default="official:0.0025:randn:600,sparse:0.05:zeros:1200:optimizer=sparse_adam/lr_final=0.005",
                    help="comma-separated name:lr:init:iterations[:key=value/key=value] distill runs (keys: lift_distill "
                         "arguments, and stop=0/1 to override --stop-at-match)")
    ap.add_argument("--eval-every", type=int, default=25)
    ap.add_argument("--average-subsets", default="2,4", help="also time average over every k-th training view")
    ap.add_argument("--stop-at-match", action="store_true", help="stop a distill run once it reaches average's accuracy")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ae-steps", type=int, default=200, help="autoencoder min_steps")
    ap.add_argument("--ae-pixels", type=int, default=1024, help="autoencoder pixels per step")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="reuse features.zarr and autoencoder.pt found in --workdir")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from fpgs_flow.semantics.autoencoder import (AETrainConfig, evaluate_autoencoder, load_autoencoder,
                                                 save_autoencoder, train_autoencoder)
    from fpgs_flow.semantics.features import FeatureStore, extract_features, read_manifest_frames
    from fpgs_flow.semantics.labels import FEATURE_NORM, LabelsEncoder, class_keys
    from fpgs_flow.semantics.views import EncodedViews

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_lifting_"))
    work.mkdir(parents=True, exist_ok=True)
    if not args.city.exists():
        from fpgs_flow.samples.city import generate_city

        generate_city(args.city, size=args.size, seed=0)
    if not (args.manifest / "frames.parquet").exists():
        from fpgs_flow.data.ingest import ingest

        ingest("colmap", args.city, args.manifest)
    sky_label = int(json.loads((args.city / "scene.json").read_text())["sky_label"])

    out: dict = {"benchmark": "lifting", "encoder": "labels", "feature_norm": FEATURE_NORM, "city": str(args.city),
                 "threads": args.threads}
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
                                                                pixels_per_frame=1024),
                               progress=lambda f, m: log(m) if int(f * 1000) % 100 == 0 else None)
        out["autoencoder"] = {"train_seconds": round(time.perf_counter() - t, 3), "steps": ae.steps, "epochs": ae.epochs,
                              "heldout": evaluate_autoencoder(ae.model, fstore, test_idx)}
        model = ae.model.eval()
        save_autoencoder(model, work / "autoencoder.pt", extra={"encoder": fstore.encoder})
    log(f"autoencoder {out['autoencoder']}")

    import cv2

    present = set()
    for f in frames:
        present |= {int(x) for x in np.unique(cv2.imread(str(f.semantic_path), cv2.IMREAD_UNCHANGED))}
    ids = sorted(present)
    keys = torch.from_numpy(class_keys(ids))
    out["class_ids"] = ids
    train_frames = [f for f in frames if f.row["split"] == "train"]
    views = EncodedViews(fstore, [f.row for f in train_frames], model)
    onehot = one_hot_views(train_frames, ids, (fstore.height, fstore.width))
    out["views"] = len(views)
    out["latent_abs_mean"] = float(np.abs(views.maps).astype(np.float32).mean())
    specs = [s for s in args.distill.split(",") if s]
    subsets_k = tuple(int(x) for x in args.average_subsets.split(",") if x)
    scenes = [s for s in args.scenes.split(",") if s]
    unknown = set(scenes) - {"surfels", "recon"}
    if unknown:
        ap.error(f"unknown scenes {sorted(unknown)}")

    if "surfels" in scenes:
        levels = [int(x) for x in args.levels.split(",")]
        g, truth, boundary, spacing = adaptive_surfels(train_frames[:: args.source_every], levels=levels,
                                                       scale=args.scale, opacity=args.opacity)
        opacity = torch.sigmoid(g.opacity_logits).numpy().astype(np.float64)
        res = run_scene("surfels", g, np.searchsorted(ids, truth), opacity,
                        {"interior": (~boundary).astype(np.float64), "boundary": boundary.astype(np.float64)},
                        views, onehot, model, keys, specs, args.eval_every, args.stop_at_match, subsets_k)
        res["construction"] = {"from": "ground-truth depth maps (not a reconstruction)", "levels_px": levels,
                               "source_views": len(train_frames[:: args.source_every]), "sigma_x_spacing": args.scale,
                               "opacity": args.opacity, "boundary_share": float(boundary.mean()),
                               "count_per_spacing": {str(s): int((spacing == s).sum()) for s in levels}}
        out["surfels"] = res

    if "recon" in scenes:
        from fpgs_flow.gaussians.store import GaussianStore
        from fpgs_flow.gaussians.tensors import GaussianTensors

        store_path = args.recon_store
        if store_path is None:
            t = time.perf_counter()
            store_path = train_reconstruction(args.manifest, work / "recon", args.recon_iterations, 0.0)
            out["recon_train_seconds"] = round(time.perf_counter() - t, 1)
        store = GaussianStore.open(store_path)
        g = GaussianTensors.from_store(store).detach()
        tr = truth_from_ground_truth(g.means.double().numpy(), frames, sky_label, args.depth_tol)
        has = tr["label"] >= 0
        opacity = torch.sigmoid(g.opacity_logits).double().numpy()
        truth_idx = np.where(has, np.searchsorted(ids, np.where(has, tr["label"], ids[0])), -1)
        unanimous = (tr["agreement"] >= 1.0).astype(np.float64)
        res = run_scene("recon", g, truth_idx, opacity * has, {"unanimous": unanimous}, views, onehot, model, keys,
                        specs, args.eval_every, args.stop_at_match, subsets_k)
        res["construction"] = {"store": str(store_path), "store_attrs": {k: store.attrs.get(k) for k in
                                                                         ("iteration", "psnr_test") if k in store.attrs},
                               "depth_tol": args.depth_tol, "with_truth": int(has.sum()),
                               "sky_truth": int(tr["sky"].sum()),
                               "unanimous_share": float((opacity * has * unanimous).sum() / (opacity * has).sum())}
        out["recon"] = res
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
