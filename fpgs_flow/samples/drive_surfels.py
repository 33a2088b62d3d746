"""A surfel stand-in for a GPU-trained 4D drive, in the 4D scene format
(:mod:`fpgs_flow.dynamic.scene_ply`): discs placed from the synthetic
drive's ground truth (true depth, colour, labels and instance maps of its
training views), as :mod:`.surfels` places them for the town.

Per training view, pixels of a moving car (its id in the instance map and a
box at the view's frame) become discs of that car, moved from the world into
the unit cube of that frame's box: means by the inverse box, covariances
``B S B^T`` (B the inverse of the box's 3x3, which carries its size)
re-factorised into rotation and scales. Every other pixel is a static disc in
world coordinates. Each car gets a label of its own in the quadtree (a code
no real label uses), so no disc window spans a car and what is behind it.
Static discs come from ``max_views`` evenly spaced training views (all by
default), car discs from every training view that sees the car, so a car
seen from a few directions only is still covered. As for the town
(:func:`.surfel_scene.owner_table`), each surface patch gets its discs from
the one view that sees it finest: static patches in the world, a car's
patches in its metric box frame, so that coplanar discs of many views do not
compete for the front (the car's own ownership lifted the small drive's
held-out PSNR inside the moving boxes from 16.6 to 18.3 dB).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError

from .surfel_scene import owner_table
from .surfels import SCENE_OPTIONS, SurfelFrame, SurfelOptions, _read_label, _read_rgb, frame_surfels

#: car discs whose centre lies farther outside the box than this (cube
#: units) are silhouette pixels that hit what is behind the car: dropped
BOX_MARGIN = 0.05

#: car discs stretch at most 1/this along their foreshortened axis: a car is
#: seen from many directions, and a longer stretch from a grazing view (a
#: roof seen from behind) spills over the faces the other views see
CAR_MIN_COS = 0.7
#: ownership cells on a car's surface (m): a car is a few metres long
CAR_OWNER_VOXEL = 0.25

Progress = Callable[[float, str], None]


def _boxes_at(objects: Any, sequence: str) -> dict[int, dict[int, np.ndarray]]:
    """{frame: {instance id: obj_to_world}} of the moving boxes of a sequence."""
    out: dict[int, dict[int, np.ndarray]] = {}
    rows = [] if objects is None else objects.to_pylist()
    for r in rows:
        if r.get("sequence") not in (None, sequence) or not r.get("dynamic") or int(r["frame_index"]) < 0:
            continue
        out.setdefault(int(r["frame_index"]), {})[int(r["instance_id"])] = np.asarray(r["obj_to_world"], np.float64).reshape(4, 4)
    return out


def _static_only(fr: SurfelFrame, codes: dict[int, int]) -> SurfelFrame:
    """The frame with its moving cars' pixels neither surface nor sky (for
    the ownership of static surface patches)."""
    return replace(fr, depth=np.where(np.isin(fr.label, list(codes)), 0.0, fr.depth), _windows={})


def _view(manifest: Any, row: dict[str, Any], boxes: dict[int, np.ndarray]) -> tuple[SurfelFrame, dict[int, int]]:
    """The ground truth of a training view, moving cars relabelled with codes
    of their own; returns the frame and {code: instance id}."""
    root = Path(manifest.root)
    if not row.get("depth_path") or not row.get("semantic_path"):
        raise UserInputError(f"{manifest.path}: frame {row['frame_id']} has no depth or label map; "
                             "the drive stand-in needs a synthetic drive (fpgs-flow synth drive)")
    depth_file = root / row["depth_path"]
    if not depth_file.is_file():
        raise UserInputError(f"{depth_file}: depth map not found (give a drive written by fpgs-flow synth drive)")
    depth = np.load(depth_file).astype(np.float64)
    label = _read_label(root / row["semantic_path"]).astype(np.uint8)
    instance = _read_label(root / str(row["semantic_path"]).replace("/semantic/", "/instance/")).astype(np.int64)
    free = [c for c in range(255, -1, -1) if c not in set(np.unique(label).tolist())]
    codes: dict[int, int] = {}
    for inst in sorted(boxes):
        sel = instance == inst
        if sel.any():
            if not free:
                raise UserInputError(f"{row['frame_id']}: more moving cars than free label codes")
            code = free.pop(0)
            codes[code] = inst
            label[sel] = code
    fr = SurfelFrame(str(row["frame_id"]), depth, label, _read_rgb(manifest.image_file(row)), float(row["fx"]),
                     float(row["fy"]), float(row["cx"]), float(row["cy"]),
                     np.asarray(row["cam_to_world"], np.float64).reshape(4, 4))
    return fr, codes


def _to_box(discs: dict[str, np.ndarray], box: np.ndarray) -> dict[str, np.ndarray]:
    """World discs (means, scales, quats) in a box's unit cube, those far
    outside it dropped; returns means, log_scales, quats (w, x, y, z), rgb."""
    from scipy.spatial.transform import Rotation

    b = np.linalg.inv(box[:3, :3])
    local = (discs["means"] - box[:3, 3]) @ b.T
    keep = np.all(np.abs(local) <= 0.5 + BOX_MARGIN, axis=1)
    r = Rotation.from_quat(discs["quats"][keep][:, [1, 2, 3, 0]]).as_matrix()
    cov = r @ (discs["scales"][keep, :, None] ** 2 * np.swapaxes(r, 1, 2))
    evals, evecs = np.linalg.eigh(b @ cov @ b.T)
    evecs[:, :, 2] *= np.where(np.linalg.det(evecs) < 0, -1.0, 1.0)[:, None]  # a proper rotation
    return {"means": np.clip(local[keep], -0.5, 0.5), "log_scales": 0.5 * np.log(np.maximum(evals, 1e-20)),
            "quats": Rotation.from_matrix(evecs).as_quat()[:, [3, 0, 1, 2]], "rgb": discs["rgb"][keep]}


def _in_box_frame(fr: SurfelFrame, sel: np.ndarray, box: np.ndarray, slot: int) -> SurfelFrame:
    """The pixels ``sel`` of one car with the camera posed in that car's
    metric box frame (rotation and centre of the box, no scale), moved by
    ``slot`` x 1 km so that the ownership keys of different cars never meet."""
    u, _, vt = np.linalg.svd(box[:3, :3])
    rigid = np.eye(4)
    rigid[:3, :3] = u @ vt if np.linalg.det(u @ vt) > 0 else u @ np.diag([1.0, 1.0, -1.0]) @ vt
    rigid[:3, 3] = box[:3, 3]
    pose = np.linalg.inv(rigid) @ fr.cam_to_world
    pose[0, 3] += 1000.0 * slot
    return replace(fr, depth=np.where(sel, fr.depth, 0.0), cam_to_world=pose, _windows={})


def drive_surfels(manifest: Any, sequence: str | None = None, max_views: int | None = None,
                  opts: SurfelOptions = SCENE_OPTIONS, progress: Progress | None = None):
    """Surfels of a synthetic drive (a loaded ingest manifest) as
    GaussianTensors with ``instance_ids`` (static: world, cars: unit cube);
    see the module doc."""
    import torch

    from fpgs_flow.gaussians.layout import SH_C0
    from fpgs_flow.gaussians.tensors import GaussianTensors

    seqs = manifest.sequences or sorted({r["sequence"] for r in manifest.frame_rows()})
    seq = sequence or (seqs[0] if len(seqs) == 1 else None)
    if seq is None:
        raise UserInputError(f"{manifest.path} holds sequences {seqs}: name one")
    rows = [r for r in manifest.frame_rows("train") if r["sequence"] == seq]
    if not rows:
        raise UserInputError(f"{manifest.path}: no training frames of sequence {seq}")
    boxes = _boxes_at(manifest.objects, seq)
    n_static = len(rows) if max_views is None else min(len(rows), max_views)
    static_views = sorted(set(np.round(np.linspace(0, len(rows) - 1, n_static)).astype(int).tolist()))
    load = lambda j: _static_only(*_view(manifest, rows[static_views[j]], boxes.get(int(rows[static_views[j]]["frame_index"]), {})))  # noqa: E731
    owners = owner_table(load, len(static_views), opts)  # one view's discs per static patch, as for the town
    car_opts = replace(opts, min_cos=CAR_MIN_COS, sky_distance=None, owner_voxel=CAR_OWNER_VOXEL)
    slots = {inst: k for k, inst in enumerate(sorted({i for at in boxes.values() for i in at}))}
    pairs: list[tuple[int, int]] = []  # (view, car) of every car seen in a training view
    for i, row in enumerate(rows):
        pairs += [(i, inst) for inst in _view(manifest, row, boxes.get(int(row["frame_index"]), {}))[1].values()]

    def car_frame(j: int) -> SurfelFrame:
        i, inst = pairs[j]
        at = boxes[int(rows[i]["frame_index"])]
        fr, codes = _view(manifest, rows[i], at)
        code = next(c for c, k in codes.items() if k == inst)
        return _in_box_frame(fr, fr.label == code, at[inst], slots[inst])

    # one view's discs per patch of a car's surface (in its box frame), as for the static scene
    car_owners = owner_table(car_frame, len(pairs), car_opts)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("means", "log_scales", "quats", "rgb", "ids")}

    def add(d: dict[str, np.ndarray], inst: int) -> None:
        for k in ("means", "log_scales", "quats", "rgb"):
            parts[k].append(np.asarray(d[k], np.float64))
        parts["ids"].append(np.full(len(d["means"]), inst, np.int64))

    for i, row in enumerate(rows):
        at = boxes.get(int(row["frame_index"]), {})
        fr, codes = _view(manifest, row, at)
        cars = np.isin(fr.label, list(codes))
        if i in static_views:
            fr.owned = owners.owned(fr, static_views.index(i), opts) & ~cars
            d = frame_surfels(fr, opts)
            sel = ~np.isin(d["labels"], list(codes))
            d["log_scales"] = np.log(np.maximum(d["scales"], 1e-12))
            add({k: v[sel] for k, v in d.items()}, -1)
        if codes:
            fr.owned = np.zeros_like(cars)
            for code, inst in codes.items():
                j = pairs.index((i, inst))
                fr.owned |= car_owners.owned(_in_box_frame(fr, fr.label == code, at[inst], slots[inst]), j,
                                             car_opts) & (fr.label == code)
            d = frame_surfels(fr, car_opts)
            for code, inst in codes.items():
                sel = d["labels"] == code
                add(_to_box({k: v[sel] for k, v in d.items()}, at[inst]), inst)
        if progress is not None:
            progress((i + 1) / len(rows), f"placed surfels of {row['frame_id']} ({i + 1}/{len(rows)})")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    n = len(cat["means"])
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))  # noqa: E731
    return GaussianTensors(means=f32(cat["means"]), quats=f32(cat["quats"]), log_scales=f32(cat["log_scales"]),
                           opacity_logits=torch.full((n,), float(np.log(opts.opacity / (1 - opts.opacity)))),
                           sh=f32((cat["rgb"] - 0.5) / SH_C0)[:, None, :], instance_ids=torch.from_numpy(cat["ids"]))


def write_drive_surfels(manifest: Any, out: str | Path, sequence: str | None = None, max_views: int | None = None,
                        progress: Progress | None = None) -> dict[str, Any]:
    """Place the drive's surfels and write them as a 4D scene .ply; returns facts."""
    from fpgs_flow.gaussians.ply import write_tensors_ply

    t0 = time.perf_counter()
    g = drive_surfels(manifest, sequence, max_views, progress=progress)
    write_tensors_ply(g, out, instance_ids=True)
    ids = g.instance_ids.numpy()
    return {"gaussians": g.n, "static": int((ids < 0).sum()), "instances": len(set(ids[ids >= 0].tolist())),
            "instance_gaussians": int((ids >= 0).sum()), "seconds": round(time.perf_counter() - t0, 2)}
