"""A surfel scene of a synthetic city with a target Gaussian count, streamed
to an INRIA .ply, and its held-out PSNR (see :mod:`.surfels` for the discs).

``write_surfel_scene(root, out, target)``: one counting pass over the
training views (:func:`plan_surfels`), then one writing pass that places the
discs view by view and appends them to the file, so memory is bounded by one
view (its maps and its discs, ~25 MB at 384x288) and not by the count. With
``fit`` the placed scene is then fitted to the training views
(:mod:`.surfel_fit`; the whole scene in memory, ~170 bytes a Gaussian).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fpgs_flow.data.labels import SKY
from fpgs_flow.errors import UserInputError

from .surfel_fit import SurfelFit, check_fit, dataset_fit_views, fit_surfels
from .surfels import (SCENE_OPTIONS, TOL_GRID, SurfelFrame, SurfelOptions, _scene, count_curve, dataset_cameras,
                      dataset_frame, frame_surfels)

#: A count within this relative error of the target is on target.
COUNT_TOLERANCE = 0.10

Progress = Callable[[float, str], None]


def _pixel_keys(fr: SurfelFrame, opts: SurfelOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface pixels of a view: their flat indices, ownership keys (voxel of
    the world point x the dominant axis of its normal) and footprints (m per px
    along the surface)."""
    flat = np.flatnonzero(fr.depth.ravel() > 0)
    pc, n = fr.points.reshape(-1, 3)[flat], fr.normals.reshape(-1, 3)[flat]
    cos = np.abs((n * pc).sum(1)) / np.linalg.norm(pc, axis=1)
    fp = pc[:, 2] / fr.fx / np.maximum(cos, 1e-3)  # the true footprint: a grazing view must not own a patch
    r = fr.cam_to_world[:3, :3]
    q = np.floor((pc @ r.T + fr.cam_to_world[:3, 3]) / opts.owner_voxel).astype(np.int64) + (1 << 19)
    nw = n @ r.T
    axis = np.abs(nw).argmax(1)
    q = np.clip(q, 0, (1 << 20) - 1)
    keys = (((q[:, 0] << 20) | q[:, 1]) << 20 | q[:, 2]) << 2 | axis
    return flat, keys, fp.astype(np.float32)


def _reduce(keys: np.ndarray, fp: np.ndarray, view: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per key the smallest footprint and its view (the lowest index on ties)."""
    order = np.lexsort((view, fp, keys))
    keys, fp, view = keys[order], fp[order], view[order]
    first = np.ones(len(keys), bool)
    first[1:] = keys[1:] != keys[:-1]
    return keys[first], fp[first], view[first]


@dataclass
class Owners:
    """The training view that sees each surface patch finest (see :func:`owner_table`)."""

    keys: np.ndarray
    fp: np.ndarray
    view: np.ndarray

    def owned(self, fr: SurfelFrame, index: int, opts: SurfelOptions) -> np.ndarray:
        """(h, w) bool: surface pixels of view ``index`` that no view sees
        more than ``opts.owner_share`` times finer."""
        flat, keys, fp = _pixel_keys(fr, opts)
        at = np.clip(np.searchsorted(self.keys, keys), 0, max(0, len(self.keys) - 1))
        hit = self.keys[at] == keys
        keep = ~hit | (self.view[at] == index) | (fp <= self.fp[at] * opts.owner_share)
        out = np.zeros(fr.depth.size, bool)
        out[flat[keep]] = True
        return out.reshape(fr.depth.shape)


def owner_table(frames: Callable[[int], SurfelFrame], n: int, opts: SurfelOptions,
                progress: Progress | None = None) -> Owners:
    """One pass over the ``n`` views (``frames(i)``): per surface patch
    (``opts.owner_voxel`` cell x normal axis) the finest footprint and its view, so
    that each patch gets its discs from the view that sees it best and not
    from every view that sees it. Memory: ~16 bytes per patch."""
    report = progress or (lambda f, m: None)
    acc: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    table = (np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int32))
    for i in range(n):
        _, keys, fp = _pixel_keys(frames(i), opts)
        acc.append(_reduce(keys, fp, np.full(len(keys), i, np.int32)))
        if len(acc) == 32 or i == n - 1:  # merge now and then: the table stays one entry per patch
            table = _reduce(*(np.concatenate([t[k] for t in [table, *acc]]) for k in range(3)))
            acc = []
        report((i + 1) / n, f"ownership of surface patches: view {i + 1}/{n}")
    return Owners(*table)


def _evenly(n: int, m: int) -> np.ndarray:
    return np.unique(np.round(np.linspace(0, n - 1, m)).astype(np.int64))


@dataclass
class SurfelPlan:
    """Which training views give discs, with which options and colour tolerance, how many."""

    cameras: list[dict]  # scene.json records of the views used
    opts: SurfelOptions  # with the finest level chosen
    color_tol: float
    count: int
    target: int
    n_train: int
    owners: Owners | None
    sky_label: int = SKY

    @property
    def error(self) -> float:
        """Relative error of the count against the target."""
        return abs(self.count - self.target) / max(1, self.target)

    def frame(self, root: str | Path, i: int) -> SurfelFrame:
        fr = dataset_frame(root, self.cameras[i], self.sky_label)
        if self.owners is not None:
            fr.owned = self.owners.owned(fr, i, self.opts)
        return fr


def _curves(root: Path, cams: list[dict], sky: int, candidates: list[SurfelOptions], dedupe: bool,
            report: Progress) -> tuple[Owners | None, np.ndarray]:
    """Ownership of the views and their counts (candidate, view, tolerance)."""
    load = lambda i: dataset_frame(root, cams[i], sky)  # noqa: E731
    owners = owner_table(load, len(cams), candidates[0], lambda f, m: report(0.5 * f, m)) if dedupe else None
    curves = np.zeros((len(candidates), len(cams), len(TOL_GRID)), np.int64)
    for i in range(len(cams)):
        fr = load(i)
        if owners is not None:
            fr.owned = owners.owned(fr, i, candidates[0])
        for c, o in enumerate(candidates):
            curves[c, i] = count_curve(fr, o)
        report(0.5 + 0.5 * (i + 1) / len(cams), f"counted surfels of {cams[i]['name']}")
    return owners, curves


def plan_surfels(root: str | Path, target: int, opts: SurfelOptions = SCENE_OPTIONS, max_views: int | None = None,
                 dedupe: bool = True, progress: Progress | None = None) -> SurfelPlan:
    """Views, finest level and colour tolerance whose disc count is nearest
    ``target``. Every training view (at most ``max_views``, evenly spaced)
    with the finest level, 1 px, or else 2 or 4 px, whose counts over the
    tolerances of :data:`~.surfels.TOL_GRID` come within COUNT_TOLERANCE of
    the target; when none does, fewer views (evenly spaced) with the coarsest
    of the levels whose discs are too many; then the tolerance whose exact
    count is nearest. With ``dedupe``
    each surface patch gets discs only from the views that see it finest
    (:func:`owner_table`). UserInputError when the finest discs of every view
    are fewer than the target allows."""
    if target < 1:
        raise UserInputError(f"target Gaussian count {target}: give at least 1")
    root, report = Path(root), progress or (lambda f, m: None)
    sky = int(_scene(root).get("sky_label", SKY))
    cams = dataset_cameras(root, "train")
    if not cams:
        raise UserInputError(f"{root}: no training views in scene.json")
    n_train = len(cams)
    cams = [cams[i] for i in _evenly(len(cams), min(len(cams), max_views or len(cams)))]
    candidates = [replace(opts, levels=opts.levels[:len(opts.levels) - k]) for k in range(min(3, len(opts.levels)))]
    owners, curves = _curves(root, cams, sky, candidates, dedupe, report)
    near = [np.abs(curves[c].sum(0) - target).min() <= COUNT_TOLERANCE * target for c in range(len(candidates))]
    c = near.index(True) if any(near) else 0
    over = [k for k in range(len(candidates)) if curves[k].sum(0).min() > target]
    if not any(near) and over:  # every view even at its coarsest is too many: fewer views
        c, every = over[-1], cams
        m = len(cams)
        while m > 1 and curves[c][_evenly(len(cams), m)].sum(0).min() > target:
            m -= 1
        while True:  # fewer views own more of the town each: recount with the subset's owners
            cams = [every[i] for i in _evenly(len(every), m)]
            owners, sub = _curves(root, cams, sky, candidates[c:c + 1], dedupe, report)
            low = sub[0].sum(0).min()
            if m == 1 or low <= target * (1 + COUNT_TOLERANCE):
                break
            m = max(1, min(m - 1, int(m * target / low)))
        curves = np.zeros_like(curves[:, :len(cams)])
        curves[c] = sub[0]
    totals = curves[c].sum(0)
    j = int(np.argmin(np.abs(totals - target)))
    plan = SurfelPlan(cams, candidates[c], float(TOL_GRID[j]), int(totals[j]), int(target), n_train, owners, sky)
    if plan.count > target * (1 + COUNT_TOLERANCE):
        raise UserInputError(f"{root}: at least {plan.count} surfels from one view (asked for {target}); ask for more")
    if plan.count < target * (1 - COUNT_TOLERANCE):
        raise UserInputError(f"{root}: at most {int(totals.max())} surfels from {len(cams)} training views "
                             f"(asked for {target}); ask for fewer Gaussians or use a larger town")
    return plan


def _records(d: dict[str, np.ndarray], opacity: float) -> np.ndarray:
    """(n, 17) float32 rows in the INRIA order of :func:`fpgs_flow.gaussians.ply.ply_property_names` (SH degree 0)."""
    from fpgs_flow.gaussians.layout import SH_C0

    n = len(d["means"])
    logit = np.full((n, 1), np.log(opacity / (1.0 - opacity)))
    rows = np.concatenate([d["means"], d["normals"], (d["rgb"] - 0.5) / SH_C0, logit, np.log(d["scales"]), d["quats"]], 1)
    return np.ascontiguousarray(rows, dtype="<f4")


def write_surfel_ply(root: str | Path, out: str | Path, plan: SurfelPlan, progress: Progress | None = None) -> dict[str, Any]:
    """Stream the plan's discs into a binary little-endian INRIA .ply (SH
    degree 0, with the disc normals as ``nx ny nz``); returns facts about them."""
    from fpgs_flow.gaussians.ply import ply_header, ply_property_names

    report = progress or (lambda f, m: None)
    written, per_spacing, n_sky = 0, {}, 0
    with open(out, "wb") as f:
        f.write(ply_header(plan.count, ply_property_names(0, normals=True)))
        for i, cam in enumerate(plan.cameras):
            d = frame_surfels(plan.frame(root, i), plan.opts, plan.color_tol)
            f.write(_records(d, plan.opts.opacity).tobytes())
            written += len(d["means"])
            n_sky += int((d["labels"] == plan.sky_label).sum())
            for s, c in zip(*np.unique(d["spacing"], return_counts=True)):
                per_spacing[int(s)] = per_spacing.get(int(s), 0) + int(c)
            report((i + 1) / len(plan.cameras), f"wrote {written} surfels ({cam['name']})")
    if written != plan.count:  # the header promised plan.count rows
        raise RuntimeError(f"{out}: wrote {written} surfels, planned {plan.count}")
    return {"gaussians": written, "target": plan.target, "count_error": round(plan.error, 4),
            "views_used": len(plan.cameras), "train_views": plan.n_train, "color_tol": plan.color_tol,
            "levels_px": list(plan.opts.levels), "deduplicated": plan.owners is not None,
            "per_spacing_px": dict(sorted(per_spacing.items())), "sky": n_sky}


def write_disc_ply(g: Any, out: str | Path, rows: int = 1 << 20) -> int:
    """Write surfel GaussianTensors as a binary INRIA .ply with each disc's
    normal (its third axis) as ``nx ny nz``; returns the count."""
    from fpgs_flow.gaussians.ply import write_tensors_ply
    from fpgs_flow.gaussians.render.projection import quat_to_rotmat

    return write_tensors_ply(g, out, rows, normals=quat_to_rotmat(g.quats.detach())[:, :, 2])


def write_surfel_scene(root: str | Path, out: str | Path, target: int, opts: SurfelOptions = SCENE_OPTIONS,
                       max_views: int | None = None, dedupe: bool = True, progress: Progress | None = None,
                       fit: SurfelFit | None = None) -> dict[str, Any]:
    """Plan and write a surfel scene of about ``target`` Gaussians (see the
    module docstring); with ``fit`` of one epoch or more, the placed discs
    are then fitted to every training view (:mod:`.surfel_fit`) and the
    fitted ones written. ``out`` appears only when it is complete (a placed
    scene is written beside it first, and removed once fitted)."""
    report = progress or (lambda f, m: None)
    if fit is not None:
        check_fit(fit)  # before minutes of placing
    fitting = fit is not None and fit.epochs > 0
    share = 0.3 if fitting else 1.0  # of the progress bar: the fit is the long part
    t0 = time.perf_counter()
    out = Path(out)
    placed = out.with_name(f".{out.stem}.placed-{os.getpid()}.ply")
    try:
        plan = plan_surfels(root, target, opts, max_views, dedupe, lambda f, m: report(share * 0.6 * f, m))
        facts = write_surfel_ply(root, placed, plan, lambda f, m: report(share * (0.6 + 0.4 * f), m))
        facts["place_seconds"] = round(time.perf_counter() - t0, 2)
        if fitting:
            done = fit_surfel_scene(root, placed, out, fit, lambda f, m: report(share + (1 - share) * f, m))
            facts["fit"] = done["fit"]
        else:
            os.replace(placed, out)
    finally:
        placed.unlink(missing_ok=True)
    return {**facts, "seconds": round(time.perf_counter() - t0, 2)}


def fit_surfel_scene(root: str | Path, scene: Any, out: str | Path, fit: SurfelFit,
                     progress: Progress | None = None, start_epoch: int = 0) -> dict[str, Any]:
    """Fit ``scene`` (see :func:`load_scene`; SH degree 0, as a surfel scene
    is) to the synthetic city's training views and write it to ``out`` (an
    INRIA .ply); returns its count and the fit's facts. ``start_epoch``:
    ``scene`` is ``fit``'s result of its first epochs, and the fit resumes
    there (:func:`~.surfel_fit.fit_surfels`)."""
    t0 = time.perf_counter()
    check_fit(fit, start_epoch)  # before the load: a 3M scene takes a while
    g = load_scene(scene)
    if g.sh_degree != 0:
        raise UserInputError(f"{scene}: SH degree {g.sh_degree}; the surfel fit takes scenes of degree 0")
    fitted, facts = fit_surfels(g, dataset_fit_views(root), fit, progress, start_epoch)
    write_disc_ply(fitted, out)
    return {"gaussians": fitted.n, "fit": facts, "seconds": round(time.perf_counter() - t0, 2)}


def load_scene(scene: Any):
    """GaussianTensors of ``scene``: GaussianTensors, a Gaussian store folder or a .ply file."""
    import tempfile

    from fpgs_flow.gaussians.ply import import_ply
    from fpgs_flow.gaussians.tensors import GaussianTensors

    if isinstance(scene, GaussianTensors):
        return scene
    path = Path(scene)
    if path.suffix.lower() == ".ply":
        with tempfile.TemporaryDirectory(prefix="fpgs_ply_") as tmp:
            return GaussianTensors.from_store(import_ply(path, Path(tmp) / "store"))
    return GaussianTensors.from_store(path)


def heldout_psnr(scene: Any, root: str | Path, names: list[str] | None = None, backend: str = "auto",
                 device: str = "cpu", progress: Progress | None = None) -> dict[str, Any]:
    """PSNR (dB) of ``scene`` (see :func:`load_scene`) rendered from the
    synthetic city's test views (or ``names``) against their ground-truth
    images, per view and the mean; ``surface_psnr`` leaves the sky pixels out."""
    import torch

    from fpgs_flow.evaluation.metrics import psnr
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render

    from .surfels import _read_rgb

    report = progress or (lambda f, m: None)
    g = load_scene(scene).to(device)
    cams = dataset_cameras(root, "test")
    if names is not None:
        cams = [c for c in dataset_cameras(root, "train") + cams if c["name"] in set(names)]
    if not cams:
        raise UserInputError(f"{root}: no views to evaluate")
    t0 = time.perf_counter()
    views: dict[str, dict[str, float]] = {}
    for i, c in enumerate(cams):
        cam = Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], np.asarray(c["cam_to_world"]))
        with torch.no_grad():
            rgb = render(g, cam, backend=backend).rgb.clamp(0, 1).cpu().numpy()
        gt = _read_rgb(Path(root) / "images" / c["name"])
        surface = np.load(Path(root) / "depths" / f"{Path(c['name']).stem}.npy") > 0
        views[c["name"]] = {"psnr": round(psnr(rgb, gt), 3), "surface_psnr": round(psnr(rgb, gt, surface), 3)}
        report((i + 1) / len(cams), f"rendered {c['name']}: {views[c['name']]['psnr']:.2f} dB")
    return {"mean_psnr": round(float(np.mean([v["psnr"] for v in views.values()])), 3),
            "mean_surface_psnr": round(float(np.nanmean([v["surface_psnr"] for v in views.values()])), 3),
            "views": views, "gaussians": g.n, "render_seconds": round(time.perf_counter() - t0, 2)}
