"""Fidelity of the surfel stand-in on a stretch of a synthetic town's views.

The views ``--views A:B`` of the town (e.g. one orbit ring, or one road's
street runs) are taken alone: their training views place discs with the
scene's options (``surfels.SCENE_OPTIONS``, overridden by the flags) and
one owner per surface cell (``surfel_scene.owner_table``), without the
planner's count search, at one colour tolerance. The test views among them
are rendered; per view the PSNR, the PSNR on the pixels its next view also
sees, and, as the ceiling of any placement from that view, the PSNR of the
next view warped bilinearly into it through the true depth on those pixels;
and the PSNR on the pixels some training view of the stretch sees
(``psnr_trained``: a stretch alone leaves the rest of the town unseen, so
this is the score a choice is made on), with the share of those pixels the
discs leave partly uncovered (``thin_cover_trained``, alpha < 0.95: gaps
no training view sees, so no fit closes them).
``--own`` renders the training views instead (what a view's own discs give);
``--fit-epochs N`` fits the discs to the stretch's training views first
(:mod:`fpgs_flow.samples.surfel_fit`), ``--lr-scale k`` with every
learning rate times k, ``--anneal-epochs M --anneal-lr-scale a`` the last M
of the N at a instead. ``--validate`` holds every 8th training view out of
the placement and the fit and renders those instead of the test views: a
choice made on them leaves the test views unseen. Prints one JSON object.

    python benchmarks/bench_surfels.py --dataset workspace/datasets/city_large --views 128:160
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _into(t, a) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the true surface of frame ``t``'s pixels falls in frame ``a``: pixel
    coordinates (u, v) of ``a`` (for cv2.remap) and the mask of ``t``'s pixels
    that ``a`` sees (in front of it, inside it, not hidden)."""
    import cv2

    pw = t.points.reshape(-1, 3) @ t.cam_to_world[:3, :3].T + t.cam_to_world[:3, 3]
    w2c = np.linalg.inv(a.cam_to_world)
    pc = pw @ w2c[:3, :3].T + w2c[:3, 3]
    z = np.maximum(pc[:, 2], 1e-6)
    u = (pc[:, 0] / z * a.fx + a.cx - 0.5).reshape(t.depth.shape).astype(np.float32)
    v = (pc[:, 1] / z * a.fy + a.cy - 0.5).reshape(t.depth.shape).astype(np.float32)
    seen = cv2.remap(a.depth.astype(np.float32), u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    zt = pc[:, 2].reshape(t.depth.shape)
    return u, v, (t.depth > 0) & (zt > 0) & (np.abs(seen - zt) < 0.02 * seen)


def neighbour_warp(root: Path, t, nxt: dict) -> tuple[np.ndarray, np.ndarray]:
    """The next view's image warped into the scored frame ``t`` (bilinear,
    through its true depth) and the mask of its pixels the next view sees."""
    import cv2

    from fpgs_flow.samples.surfels import dataset_frame

    a = dataset_frame(root, nxt)
    u, v, seen = _into(t, a)
    return cv2.remap(a.rgb, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), seen


def seen_by_any(root: Path, frames: list, others: list[dict]) -> list[np.ndarray]:
    """Per frame of ``frames``, the mask of its surface pixels that at least one
    of the views ``others`` sees: what a placement from those views can show
    at all (a stretch taken alone leaves the rest of the town unseen). Each
    of ``others`` is read once."""
    from fpgs_flow.samples.surfels import dataset_frame

    masks = [np.zeros(t.depth.shape, bool) for t in frames]
    for o in others:
        a = dataset_frame(root, o)
        for mask, t in zip(masks, frames):
            mask |= _into(t, a)[2]
    return masks


def build(root: Path, train: list[dict], opts, tol: float):
    """GaussianTensors of the training views' discs, one owner per surface cell,
    and the disc count per spacing (px)."""
    from dataclasses import asdict

    from fpgs_flow.samples.surfel_scene import owner_table
    from fpgs_flow.samples.surfels import adaptive_surfels, dataset_frame

    frames = lambda i: dataset_frame(root, train[i])  # noqa: E731
    owners = owner_table(frames, len(train), opts)

    def owned_frames():
        for i in range(len(train)):
            fr = frames(i)
            fr.owned = owners.owned(fr, i, opts)
            yield fr

    g, _, _, spacing = adaptive_surfels(owned_frames(), **asdict(replace(opts, color_tol=tol)))
    return g, {int(s): int(c) for s, c in zip(*np.unique(spacing, return_counts=True))}


def main(argv: list[str] | None = None) -> dict:
    import torch

    from fpgs_flow.samples.surfels import SCENE_OPTIONS, _scene, dataset_frame
    from fpgs_flow.evaluation.metrics import psnr
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True, help="a folder written by `fpgs-flow synth city`")
    ap.add_argument("--views", default="128:160", help="A:B, the camera indices taken (scene.json order)")
    ap.add_argument("--tol", type=float, default=0.1, help="colour tolerance of the coarse discs")
    ap.add_argument("--levels", default=None, help="spacings in px, coarse to fine (default: the scene's)")
    ap.add_argument("--min-cos", type=float, default=None)
    ap.add_argument("--scale", type=float, default=None)
    ap.add_argument("--owner-voxel", type=float, default=SCENE_OPTIONS.owner_voxel)
    ap.add_argument("--owner-share", type=float, default=SCENE_OPTIONS.owner_share)
    ap.add_argument("--own", action="store_true", help="render the training views, not the test views")
    ap.add_argument("--fit-epochs", type=int, default=0,
                    help="then fit the discs to the stretch's training views (surfel_fit) for this many epochs")
    ap.add_argument("--lr-scale", type=float, default=1.0, help="every fit learning rate times this")
    ap.add_argument("--anneal-epochs", type=int, default=0, help="the last this many fit epochs at --anneal-lr-scale")
    ap.add_argument("--anneal-lr-scale", type=float, default=1.0, help="every rate of the anneal epochs times this")
    ap.add_argument("--validate", action="store_true",
                    help="hold every 8th training view out of placement and fit, and render those (not the test views)")
    a = ap.parse_args(argv)
    changes = {k: v for k, v in {"min_cos": a.min_cos, "scale": a.scale}.items() if v is not None}
    changes.update(owner_voxel=a.owner_voxel, owner_share=a.owner_share)
    if a.levels:
        changes["levels"] = tuple(int(x) for x in a.levels.split(","))
    opts = replace(SCENE_OPTIONS, **changes)
    scene = _scene(a.dataset)
    lo, hi = (int(x) for x in a.views.split(":"))
    cams, tests = scene["cameras"], set(scene["test_images"])
    train = [c for c in cams[lo:hi] if c["name"] not in tests]
    held = train[4::8] if a.validate else []
    train = [c for c in train if c not in held]
    shown = held or (train[:4] if a.own else [c for c in cams[lo:hi] if c["name"] in tests])
    t0 = time.perf_counter()
    g, per_spacing = build(a.dataset, train, opts, a.tol)
    fit_facts = None
    if a.fit_epochs:
        from fpgs_flow.samples.surfel_fit import SurfelFit, dataset_fit_views, fit_surfels

        names = {c["name"] for c in train}
        fit = SurfelFit(epochs=a.fit_epochs, lr_scale=a.lr_scale, anneal_epochs=a.anneal_epochs,
                        anneal_lr_scale=a.anneal_lr_scale)
        g, fit_facts = fit_surfels(g, [v for v in dataset_fit_views(a.dataset) if v.name in names], fit)
    views = {}
    frames = [dataset_frame(a.dataset, c) for c in shown]
    for c, frame, trained in zip(shown, frames, seen_by_any(a.dataset, frames, train)):
        cam = Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], np.asarray(c["cam_to_world"]))
        with torch.no_grad():
            out = render(g, cam)
        rgb, alpha, gt = out.rgb.clamp(0, 1).numpy(), out.alpha.numpy(), frame.rgb
        # surface pixels the discs leave partly uncovered (gaps a training view cannot see)
        rec = {"psnr": round(psnr(rgb, gt), 3), "thin_cover": round(float((alpha[frame.depth > 0] < 0.95).mean()), 4)}
        rec.update(trained_share=round(float(trained.mean()), 3), psnr_trained=round(psnr(rgb, gt, trained), 3),
                   thin_cover_trained=round(float((alpha[trained] < 0.95).mean()), 4))
        k = int(Path(c["name"]).stem.split("_")[-1])
        if not a.own and k + 1 < len(cams):
            warped, seen = neighbour_warp(a.dataset, frame, cams[k + 1])
            rec.update(seen_by_next=round(float(seen.mean()), 3), psnr_seen=round(psnr(rgb, gt, seen), 3),
                       psnr_unseen=round(psnr(rgb, gt, ~seen), 3), warp_ceiling_seen=round(psnr(warped, gt, seen), 3))
        views[c["name"]] = rec
    def mean(key: str) -> float | None:
        vals = [v[key] for v in views.values() if key in v and np.isfinite(v[key])]  # nan: an empty mask
        return round(float(np.mean(vals)), 3) if vals else None

    out = {"views": a.views, "train_views": len(train), "discs": g.n, "per_spacing_px": per_spacing,
           "options": {"tol": a.tol, "levels": list(opts.levels), "min_cos": opts.min_cos, "scale": opts.scale,
                       "owner_voxel": a.owner_voxel, "owner_share": a.owner_share, "lr_scale": a.lr_scale,
                       "anneal_epochs": a.anneal_epochs, "anneal_lr_scale": a.anneal_lr_scale,
                       "rendered": "held-out training views" if held else "train" if a.own else "test"},
           "mean_psnr": mean("psnr"), "mean_thin_cover": mean("thin_cover"),
           "mean_psnr_trained": mean("psnr_trained"), "mean_thin_cover_trained": mean("thin_cover_trained"),
           "mean_psnr_seen": mean("psnr_seen"), "mean_warp_ceiling_seen": mean("warp_ceiling_seen"),
           "fit": fit_facts, "per_view": views, "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
