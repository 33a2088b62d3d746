"""Surfel Gaussians from a synthetic dataset's ground truth: flat discs placed
from the true depth, colour, labels and normals of its training views, a
stand-in for a GPU-trained scene (no training needed).

Per view, an adaptive quadtree over the image (spacings ``levels`` px, coarse
to fine, each dividing the one before): a cell of spacing s becomes one disc
at its centre pixel when no coarser cell holding it did and its +-2 sigma
window (sigma = ``scale`` * s px) is "pure": one label, all surface (or all
sky), one plane (normals and plane offsets agree within ``plane_tol``) and,
with ``color_tol``, a colour range at most ``color_tol``; at the finest level
every free cell with a valid centre is taken (``strict=False``) or only pure
ones (``strict=True``, the lifting benchmark's label-exact discs). A disc lies
in its surface: axes (t1, t2, n) with n the depth-map normal facing the
camera and t1 the foreshortened direction, sigmas (s/cos, s, thickness * s)
* ``scale`` * z / fx, so it covers the surface its pixels show; colour = the
centre pixel (SH DC), opacity ``opacity``. Sky pixels (with ``sky_distance``)
become camera-facing discs that far along their rays.

The count knob (:func:`plan_surfels`): the number of discs of a view is a
step function of ``color_tol`` (a cell is taken for tolerances in
[its colour range, the smallest colour range of its pure ancestors)), so one
counting pass over the views gives the exact count for every tolerance of a
grid and every subset of views. The plan uses as many evenly spaced training
views as the target allows (all of them unless even the coarsest discs of all
views exceed it) and the tolerance whose count is nearest the target; the
writing pass reproduces that count exactly.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.data.labels import SKY
from fpgs_flow.errors import UserInputError

#: Tolerances the planner chooses from (a colour range is at most 1: at 1
#: only label, validity and plane purity are left).
TOL_GRID = np.concatenate([[0.0], np.geomspace(0.002, 1.0, 200)])


@dataclass(frozen=True)
class SurfelOptions:
    levels: tuple[int, ...] = (8, 4, 2, 1)  # spacings in px, coarse to fine
    scale: float = 0.5  # sigma as a fraction of the spacing
    opacity: float = 0.9
    max_depth: float | None = 100.0  # farther pixels get no disc (None: no limit)
    thickness: float = 0.1  # sigma along the normal / in-plane sigma
    min_cos: float = 0.2  # limit of the foreshortening stretch 1/cos
    strict: bool = True  # finest level too only where the window is pure
    color_tol: float | None = None  # max colour range of a coarse disc's window
    plane_tol: float | None = None  # max normal range, and plane-offset range / depth, of a window
    sky_distance: float | None = None  # metres along the ray of sky discs (None: no sky)
    # Ownership (surfel_scene.owner_table): cells of this size (m) x normal
    # axis, and the footprint share within which a view keeps a pixel that a
    # finer view also sees. One owner per cell (share 1.0): where several
    # views' discs overlap on one surface, the front-most wins the compositing
    # whatever its sampling, which cost more than the seams it closed; cells
    # of 0.5 m (a few pixels of most views) keep ownership borders from
    # splitting the quadtree into 1 px discs (docs/benchmarks.md, City scale).
    owner_voxel: float = 0.5
    owner_share: float = 1.0


#: Options for a scene to render: no holes at label boundaries, sky discs,
#: discs refined where colour or geometry changes. A disc stretches up to 5x
#: along its foreshortened axis (``min_cos`` 0.2): a shorter stretch leaves
#: rows of discs with gaps between them on ground seen grazing, which no
#: training view sees and so no fit closes, while the petals of a longer
#: one are seen and fitted away (held-out training views of a street
#: stretch: 19.6 dB at a 2x stretch, 23.4 dB at 5x; docs/benchmarks.md).
SCENE_OPTIONS = SurfelOptions(levels=(32, 16, 8, 4, 2, 1), max_depth=None, strict=False, color_tol=0.1,
                              plane_tol=0.02, sky_distance=20_000.0, min_cos=0.2)


@dataclass
class SurfelFrame:
    """Ground truth of one view (OpenCV camera axes, pixel centres at +0.5)."""

    name: str
    depth: np.ndarray  # (h, w) float64 camera z-depth, 0 = sky
    label: np.ndarray  # (h, w) uint8 label ids
    rgb: np.ndarray  # (h, w, 3) float32 in [0, 1]
    fx: float
    fy: float
    cx: float
    cy: float
    cam_to_world: np.ndarray  # (4, 4)
    sky_label: int = SKY
    owned: np.ndarray | None = None  # (h, w) bool: surface pixels that may get a disc (None: all)
    # window statistics per (spacing, options) key, shared by the candidate
    # level sets of the planner (see :func:`_window_stats`)
    _windows: dict = field(default_factory=dict, repr=False, compare=False)

    # The ownership keys, the counting pass and the discs all need the point
    # map and its normals: computed once per frame.
    @cached_property
    def points(self) -> np.ndarray:
        """(h, w, 3) camera-space points."""
        return points_cam(self.depth, self.fx, self.fy, self.cx, self.cy)

    @cached_property
    def normals(self) -> np.ndarray:
        """(h, w, 3) camera-space unit normals of :attr:`points`."""
        return robust_normals(self.points)


# ------------------------------------------------------------------ frames
def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise UserInputError(f"{path}: image missing or unreadable")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255


def _read_label(path: Path) -> np.ndarray:
    import cv2

    lab = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if lab is None:
        raise UserInputError(f"{path}: label map missing or unreadable")
    return lab


def load_frame(fr: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth float64, labels, rgb float32 0..1) of a manifest frame record
    (:func:`fpgs_flow.semantics.features.read_manifest_frames`) of a synthetic city."""
    depth = np.load(Path(fr.image_path).parents[1] / fr.row["depth_path"]).astype(np.float64)
    return depth, _read_label(Path(fr.semantic_path)), _read_rgb(Path(fr.image_path))


def manifest_frame(fr: Any) -> SurfelFrame:
    depth, lab, img = load_frame(fr)
    r = fr.row
    return SurfelFrame(str(r["frame_id"]), depth, lab, img, r["fx"], r["fy"], r["cx"], r["cy"],
                       np.asarray(r["cam_to_world"], np.float64).reshape(4, 4))


def _scene(root: str | Path) -> dict:
    path = Path(root) / "scene.json"
    if not path.is_file():
        raise UserInputError(f"{path}: not found; give a folder written by `fpgs-flow synth city`")
    return json.loads(path.read_text())


def dataset_cameras(root: str | Path, split: str = "train") -> list[dict]:
    """Camera records (scene.json) of a synthetic city's ``train`` or ``test`` views."""
    scene = _scene(root)
    test = set(scene["test_images"])
    return [c for c in scene["cameras"] if (c["name"] in test) == (split == "test")]


def dataset_frame(root: str | Path, cam: dict, sky_label: int = SKY) -> SurfelFrame:
    root, stem = Path(root), Path(cam["name"]).stem
    return SurfelFrame(cam["name"], np.load(root / "depths" / f"{stem}.npy").astype(np.float64),
                       _read_label(root / "semantics" / f"{stem}.png"), _read_rgb(root / "images" / cam["name"]),
                       cam["fx"], cam["fy"], cam["cx"], cam["cy"],
                       np.asarray(cam["cam_to_world"], np.float64).reshape(4, 4), sky_label)


# ------------------------------------------------------------------ geometry
def points_cam(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(h, w, 3) camera-space points of a z-depth map."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([(u + 0.5 - cx) / fx * depth, (v + 0.5 - cy) / fy * depth, depth], -1)


def robust_normals(p: np.ndarray) -> np.ndarray:
    """Camera-space unit normals of a (h, w, 3) point map. Per image axis the
    shorter of the two one-sided differences is used, so a pixel beside a depth
    discontinuity takes the slope of its own surface."""

    def diff(axis: int) -> np.ndarray:
        d = np.diff(p, axis=axis)
        pad_f = [(0, 0)] * 3
        pad_b = [(0, 0)] * 3
        pad_f[axis] = (0, 1)
        pad_b[axis] = (1, 0)
        f = np.pad(d, pad_f, mode="edge")
        b = np.pad(d, pad_b, mode="edge")
        pick = np.linalg.norm(f, axis=-1, keepdims=True) <= np.linalg.norm(b, axis=-1, keepdims=True)
        return np.where(pick, f, b)

    n = np.cross(diff(1), diff(0))
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


# ------------------------------------------------------------------ quadtree
@dataclass
class _Level:
    s: int
    need: np.ndarray  # (nh, nw) colour tolerance the cell needs (inf: never taken)
    anc: np.ndarray  # (nh, nw) smallest need of its ancestors (inf: none can be taken)
    cv: np.ndarray  # (nh, nw) centre rows
    cu: np.ndarray  # (nh, nw) centre columns
    pure: np.ndarray  # (h, w) label constant over the window


def _check_levels(levels: Sequence[int]) -> list[int]:
    lv = [int(s) for s in levels]
    if not lv or any(s < 1 for s in lv) or any(a <= b or a % b for a, b in zip(lv, lv[1:])):
        raise UserInputError(f"surfel levels {tuple(levels)}: give spacings >= 1, coarse to fine, each dividing the one before")
    return lv


def _window_range(img: np.ndarray, k: np.ndarray) -> np.ndarray:
    import cv2

    r = cv2.dilate(img, k, borderType=cv2.BORDER_REPLICATE) - cv2.erode(img, k, borderType=cv2.BORDER_REPLICATE)
    return r.max(-1) if r.ndim == 3 else r


def _window_stats(fr: SurfelFrame, opts: SurfelOptions, s: int) -> dict[str, np.ndarray]:
    """Per pixel, over the +-2 sigma window of spacing ``s``: label purity,
    all surface, all sky, flatness (``plane_tol``) and colour range. The same
    for every candidate level set, so cached on the frame."""
    import cv2

    key = (s, opts.scale, opts.max_depth, opts.sky_distance is not None, opts.plane_tol)
    cached = fr._windows.get(key)
    if cached is not None and cached["owned"] is fr.owned:  # stale once ``owned`` is set
        return cached
    surf = (fr.depth > 0) & (fr.depth < (opts.max_depth or np.inf))
    if fr.owned is not None:
        surf &= fr.owned
    sky = (fr.depth <= 0) & (fr.label == fr.sky_label) if opts.sky_distance else np.zeros(fr.depth.shape, bool)
    r = max(1, int(np.ceil(2 * opts.scale * s)))  # +-2 sigma
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    out = {"surf": surf, "sky": sky, "pure": cv2.erode(fr.label, k) == cv2.dilate(fr.label, k),
           "all_surf": cv2.erode(surf.astype(np.uint8), k, borderType=cv2.BORDER_REPLICATE) > 0,
           "all_sky": cv2.erode(sky.astype(np.uint8), k, borderType=cv2.BORDER_REPLICATE) > 0,
           "k": k, "owned": fr.owned}
    if opts.plane_tol is not None:
        offset = (fr.normals * fr.points).sum(-1).astype(np.float32)  # of the pixel's plane from the camera (m)
        out["flat"] = ((_window_range(fr.normals.astype(np.float32), k) <= opts.plane_tol)
                       & (_window_range(offset, k) <= opts.plane_tol * fr.depth))
    fr._windows[key] = out
    return out


def _levels(fr: SurfelFrame, opts: SurfelOptions) -> list[_Level]:
    h, w = fr.depth.shape
    lv = _check_levels(opts.levels)
    out: list[_Level] = []
    for s in lv:
        win = _window_stats(fr, opts, s)
        surf, sky, pure = win["surf"], win["sky"], win["pure"]
        ok = pure & (win["all_surf"] | win["all_sky"])
        if opts.plane_tol is not None and s != lv[-1]:
            ok &= win["flat"] | win["all_sky"]
        nh, nw = -(-h // s), -(-w // s)
        ci, cj = np.mgrid[0:nh, 0:nw]
        cv_, cu_ = np.minimum(ci * s + s // 2, h - 1), np.minimum(cj * s + s // 2, w - 1)
        if s == lv[-1] and not opts.strict:
            need = np.where(surf | sky, 0.0, np.inf)[cv_, cu_]
        elif opts.color_tol is not None and s != lv[-1]:
            if "crange" not in win:
                win["crange"] = _window_range(fr.rgb, win["k"])
            need = np.where(ok, win["crange"], np.inf)[cv_, cu_]
        else:
            need = np.where(ok, 0.0, np.inf)[cv_, cu_]
        if out:  # the smallest need over the coarser cells that hold this one
            up = out[-1]
            pi, pj = (np.arange(nh) * s) // up.s, (np.arange(nw) * s) // up.s
            anc = np.minimum(up.anc, up.need)[np.ix_(pi, pj)]
        else:
            anc = np.full((nh, nw), np.inf)
        out.append(_Level(s, need, anc, cv_, cu_, pure))
    return out


def count_curve(fr: SurfelFrame, opts: SurfelOptions, tols: np.ndarray = TOL_GRID) -> np.ndarray:
    """Number of discs of one view at each colour tolerance of ``tols`` (ascending)."""
    total = np.zeros(len(tols), np.int64)
    for lev in _levels(fr, opts):
        a, b = lev.need.ravel(), np.maximum(lev.need, lev.anc).ravel()  # taken iff a <= tol < b
        total += np.searchsorted(np.sort(a), tols, side="right") - np.searchsorted(np.sort(b), tols, side="right")
    return total


def frame_surfels(fr: SurfelFrame, opts: SurfelOptions, tol: float | None = None) -> dict[str, np.ndarray]:
    """Discs of one view in world coordinates: ``means``, ``scales`` (sigmas),
    ``quats`` (w, x, y, z), ``normals``, ``rgb``, ``labels``, ``boundary``
    (finest disc whose label window is not pure), ``spacing`` (px)."""
    from scipy.spatial.transform import Rotation

    tol = (opts.color_tol or 0.0) if tol is None else tol
    p, normals = fr.points, fr.normals
    levels = _levels(fr, opts)
    c2w = np.asarray(fr.cam_to_world, np.float64)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("means", "scales", "quats", "normals", "rgb", "labels",
                                                           "boundary", "spacing")}
    for lev in levels:
        ai, aj = np.nonzero((lev.need <= tol) & (lev.anc > tol))
        if len(ai) == 0:
            continue
        v, u = lev.cv[ai, aj], lev.cu[ai, aj]
        xc, n = p[v, u], normals[v, u]
        sky = fr.depth[v, u] <= 0
        if sky.any():  # camera-facing discs far along the pixel rays
            d = np.stack([(u[sky] + 0.5 - fr.cx) / fr.fx, (v[sky] + 0.5 - fr.cy) / fr.fy, np.ones(sky.sum())], 1)
            xc[sky] = d / np.linalg.norm(d, axis=1, keepdims=True) * opts.sky_distance
            n[sky] = -xc[sky] / opts.sky_distance
        z = xc[:, 2]
        ray = xc / np.linalg.norm(xc, axis=1, keepdims=True)
        n = np.where(((n * ray).sum(1) > 0)[:, None], -n, n)  # face the camera
        cos = np.clip(np.abs((n * ray).sum(1)), opts.min_cos, 1.0)
        t1 = ray - (ray * n).sum(1, keepdims=True) * n  # foreshortened direction in the surface
        t1n = np.linalg.norm(t1, axis=1, keepdims=True)
        alt = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
        alt /= np.linalg.norm(alt, axis=1, keepdims=True)
        t1 = np.where(t1n > 1e-6, t1 / np.maximum(t1n, 1e-12), alt)
        rot = c2w[:3, :3] @ np.stack([t1, np.cross(n, t1), n], -1)  # local x, y, z axes in world
        sig = opts.scale * lev.s * z / fr.fx
        parts["means"].append(xc @ c2w[:3, :3].T + c2w[:3, 3])
        parts["scales"].append(np.stack([sig / cos, sig, opts.thickness * sig], 1))
        parts["quats"].append(Rotation.from_matrix(rot).as_quat()[:, [3, 0, 1, 2]])
        parts["normals"].append(rot[:, :, 2])
        parts["rgb"].append(fr.rgb[v, u])
        parts["labels"].append(fr.label[v, u])
        parts["boundary"].append(~lev.pure[v, u] if lev.s == levels[-1].s else np.zeros(len(v), bool))
        parts["spacing"].append(np.full(len(v), lev.s))
    empty = {"means": (0, 3), "scales": (0, 3), "quats": (0, 4), "normals": (0, 3), "rgb": (0, 3)}
    return {k: np.concatenate(v) if v else np.zeros(empty.get(k, (0,)), bool if k == "boundary" else np.float64)
            for k, v in parts.items()}


def adaptive_surfels(frames: Iterable[Any], levels: Sequence[int] = (8, 4, 2, 1), scale: float = 0.5,
                     opacity: float = 0.9, max_depth: float | None = 100.0, thickness: float = 0.1,
                     min_cos: float = 0.2, strict: bool = True, **more: Any):
    """Flat surfels of the frames (:class:`SurfelFrame` or manifest frame records)
    in memory; ``more``: other :class:`SurfelOptions` fields.

    Returns (GaussianTensors, label per Gaussian, boundary flag per Gaussian, spacing in px per Gaussian)."""
    import torch

    from fpgs_flow.gaussians.layout import SH_C0
    from fpgs_flow.gaussians.tensors import GaussianTensors

    opts = SurfelOptions(tuple(levels), scale, opacity, max_depth, thickness, min_cos, strict, **more)
    chunks = [frame_surfels(f if isinstance(f, SurfelFrame) else manifest_frame(f), opts) for f in frames]
    if not chunks:
        raise UserInputError("no frames to place surfels from")
    cat = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    n = len(cat["means"])
    g = GaussianTensors(
        means=torch.from_numpy(cat["means"].astype(np.float32)),
        quats=torch.from_numpy(cat["quats"].astype(np.float32)),
        log_scales=torch.from_numpy(np.log(cat["scales"]).astype(np.float32)),
        opacity_logits=torch.full((n,), float(np.log(opacity / (1 - opacity)))),
        sh=torch.from_numpy(((cat["rgb"] - 0.5) / SH_C0).astype(np.float32))[:, None, :],
    )
    return g, cat["labels"].astype(np.int64), cat["boundary"].astype(bool), cat["spacing"].astype(np.int64)
