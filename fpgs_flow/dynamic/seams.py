"""Seams after stylisation (issue 34 item 4): the warp error of consecutive
frames that straddle a segment boundary against that of consecutive frames
inside one segment.

A drive reconstructed in segments is merged into one store, lifted once and
stylised once per style, so a Gaussian has one colour in every frame and a
boundary costs only what the merge left there (surfaces one segment fitted
and the next one sees). A stylisation per segment, each segment's frames
drawn from its own stylised store, gives the surfaces two segments share two
colours, which change at once between the last frame of one segment and the
first of the next: the straddling pair's warp error shows it.

The measure is the project's temporal consistency (``bench_4d.py``, the
report): correspondences come from the ORIGINAL renders' depth, the camera
poses and the boxes' motion (:func:`.warp.dynamic_depth_correspondence`);
a pair's error is the RMSE of the warped earlier frame against the later one
over the valid pixels. "3D / 2D" divides the mean error of a stylised drive
by that of a 2D per-frame stylisation of the same original frames on the
same pairs, which factors out how much the view changes between the two
frames. The seam ratio is the 3D / 2D ratio of the straddling pairs over
that of the inner pairs. Inside the moving boxes (the frame's projected
boxes, :func:`.metrics.box_mask`, valid pixels only) the errors are taken
the same way, per pair with at least ``min_box_pixels`` such pixels.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .boxes import BoxTracks
from .render import FrameRender, camera_at
from .segments import SegmentLayout

#: the seam ratio the issue asks for: straddling pairs' 3D / 2D at most this times the inner pairs'
SEAM_LIMIT = 1.2


@dataclass
class DriveFrame:
    """One posed frame of one camera, rendered from the original (unstylised) drive."""

    frame: int
    camera_name: str
    render: FrameRender  # rgb, depth, alpha, camera, box transforms
    instances: np.ndarray  # (H, W) instance id making up each pixel, -1 static or empty
    boxes: np.ndarray  # (H, W) bool: inside a projected moving box
    latents: np.ndarray | None = None  # (H, W, d) rendered latents divided by alpha


@dataclass
class PairWarp:
    """The warp errors of one pair of consecutive frames of one camera."""

    camera_name: str
    source: int  # frame index of the earlier frame (warped into the later one)
    target: int
    straddles: bool  # the two frames belong to different segments
    valid_fraction: float
    box_pixels: int  # valid pixels inside the moving boxes
    error: dict[str, float] = field(default_factory=dict)  # method -> warp error (RMSE, colours in [0, 1])
    box_error: dict[str, float] = field(default_factory=dict)  # method -> inside the boxes (NaN: too few pixels)


def render_drive_frames(gaussians, tracks: BoxTracks, rows: Sequence[Mapping[str, Any]], *,
                        cameras: Sequence[str] | None = None, frames: Sequence[int] | None = None,
                        scale: float = 1.0, latents: bool = False) -> list[DriveFrame]:
    """The original renders of every posed frame (``frames``: only these) of
    ``cameras`` (None: all in ``rows``), camera by camera in frame order, at
    SH degree 0 (Lambertian, as the consistency evaluation renders);
    ``latents``: also the rendered semantic latents (for a semantic 2D baseline)."""
    import torch

    from ..evaluation.baseline2d import normalize_rendered_features
    from ..gaussians.render import render
    from .metrics import box_mask
    from .warp import instance_map

    names = sorted({str(r["camera"]) for r in rows}) if cameras is None else list(cameras)
    want = None if frames is None else {int(f) for f in frames}
    out = []
    for name in names:
        posed = sorted({int(r["frame_index"]) for r in rows if str(r["camera"]) == name})
        for f in (p for p in posed if want is None or p in want):
            cam = camera_at(rows, f, name, scale)
            tf = tracks.transforms_at(float(f))
            with torch.no_grad():
                feats = gaussians.latents if latents and gaussians.latents is not None else None
                res = render(gaussians, cam, instance_transforms=tf, sh_degree=0, features=feats)
            fr = FrameRender(float(f), res.rgb.clamp(0, 1).numpy(), res.depth.numpy(), res.alpha.numpy(), cam, tf)
            lat = None if feats is None else normalize_rendered_features(res.features.numpy(), fr.alpha)
            out.append(DriveFrame(f, name, fr, instance_map(gaussians, cam, tf), box_mask(cam, tf), lat))
    return out


def render_frames_rgb(frames: Sequence[DriveFrame], tracks: BoxTracks,
                      gaussians_for: Callable[[DriveFrame], Any]) -> list[np.ndarray]:
    """(H, W, 3) renders of the original frames' cameras and boxes from the
    Gaussians ``gaussians_for(frame)`` gives (one stylised drive for all, or
    a frame's own segment's), at SH degree 0."""
    import torch

    from ..gaussians.render import render

    out = []
    with torch.no_grad():
        for d in frames:
            res = render(gaussians_for(d), d.render.camera, instance_transforms=d.render.transforms, sh_degree=0)
            out.append(res.rgb.clamp(0, 1).numpy())
    return out


def stylise_frames_2d(frames: Sequence[DriveFrame], dictionary, nets, options, *,
                      decode: Callable | None = None, alpha_min: float = 0.5) -> list[np.ndarray]:
    """The 2D per-frame baseline: each original render stylised on its own
    (:func:`fpgs_flow.evaluation.baseline2d.stylize_image_2d`), with the
    frames' rendered latents as semantics when the options are semantic."""
    from ..evaluation.baseline2d import stylize_image_2d

    return [stylize_image_2d(d.render.rgb, dictionary, nets, semantic_inputs=d.latents if options.semantic else None,
                             decode=decode, mask=d.render.alpha >= alpha_min, options=options) for d in frames]


def consecutive_pairs(frames: Sequence[DriveFrame], layout: SegmentLayout) -> list[tuple[int, int, bool]]:
    """(i, j, straddles) for each camera's consecutive frames i -> j (list
    positions); ``straddles``: their owning segments differ."""
    owner = layout.owner_of_frames(np.array([d.frame for d in frames], np.int64)) if frames else []
    pairs = []
    for i in range(len(frames) - 1):
        a, b = frames[i], frames[i + 1]
        if a.camera_name == b.camera_name and b.frame > a.frame:
            pairs.append((i, i + 1, bool(owner[i] != owner[i + 1])))
    return pairs


def pair_warp_errors(frames: Sequence[DriveFrame], pairs: Sequence[tuple[int, int, bool]],
                     images: Mapping[str, Sequence[np.ndarray]], *, min_box_pixels: int = 20,
                     alpha_min: float = 0.5, rel_tol: float = 0.05) -> list[PairWarp]:
    """Each pair's warp error for every method's images (one per frame, in
    the order of ``frames``), the earlier frame warped into the later one."""
    from ..evaluation.warp import Correspondence, warp_error
    from .warp import dynamic_depth_correspondence

    for m, imgs in images.items():
        if len(imgs) != len(frames):
            raise ValueError(f"method {m!r} has {len(imgs)} images for {len(frames)} frames")
    out = []
    for i, j, straddles in pairs:
        s, t = frames[i].render, frames[j].render
        corr = dynamic_depth_correspondence(t.camera, t.depth, frames[j].instances, t.transforms, s.camera, s.depth,
                                            s.transforms, alpha_t=t.alpha, alpha_s=s.alpha, alpha_min=alpha_min,
                                            rel_tol=rel_tol)
        inside = corr.valid & frames[j].boxes
        in_box = Correspondence(corr.grid, inside, corr.method)
        enough = int(inside.sum()) >= min_box_pixels
        p = PairWarp(frames[i].camera_name, frames[i].frame, frames[j].frame, straddles, corr.valid_fraction,
                     int(inside.sum()))
        for m, imgs in images.items():
            p.error[m] = warp_error(imgs[j], imgs[i], corr)
            p.box_error[m] = warp_error(imgs[j], imgs[i], in_box) if enough else math.nan
        out.append(p)
    return out


def _mean(values: Sequence[float]) -> float:
    v = [x for x in values if np.isfinite(x)]
    return float(np.mean(v)) if v else math.nan


def _ratio(a: float, b: float) -> float:
    return a / b if np.isfinite(a) and np.isfinite(b) and b > 0 else math.nan


def _group(pairs: Sequence[PairWarp], method: str, baseline: str, box: bool = False) -> dict[str, Any]:
    err = (lambda p: p.box_error) if box else (lambda p: p.error)
    use = [p for p in pairs if np.isfinite(err(p)[method]) and np.isfinite(err(p)[baseline])]
    a, b = _mean([err(p)[method] for p in use]), _mean([err(p)[baseline] for p in use])
    return {"pairs": len(use), "warp_3d": a, "warp_2d": b, "ratio_3d_over_2d": _ratio(a, b),
            **({"box_pixels": int(sum(p.box_pixels for p in use))} if box else {})}


def seam_summary(pairs: Sequence[PairWarp], method: str, baseline: str, *, limit: float = SEAM_LIMIT,
                 reference: str | None = None) -> dict[str, Any]:
    """The 3D / 2D ratio (``method`` over ``baseline``) of the pairs inside
    segments and of those that straddle a boundary, their quotient (the seam
    ratio, ``met`` when at most ``limit``), and the errors inside the moving
    boxes (all pairs); ``reference`` (e.g. the unstylised renders) is
    reported beside them."""
    inner = [p for p in pairs if not p.straddles]
    across = [p for p in pairs if p.straddles]
    w, s = _group(inner, method, baseline), _group(across, method, baseline)
    seam = _ratio(s["ratio_3d_over_2d"], w["ratio_3d_over_2d"])
    boxes = {"all": _group(pairs, method, baseline, box=True), "inside_segments": _group(inner, method, baseline, box=True),
             "straddling": _group(across, method, baseline, box=True)}
    if reference is not None:
        for g, ps in (("inside_segments", inner), ("straddling", across)):
            (w if g == "inside_segments" else s)["warp_reference"] = _mean([p.error[reference] for p in ps])
        boxes["all"]["warp_reference"] = _mean([p.box_error[reference] for p in pairs if np.isfinite(p.box_error[method])])
    return {"inside_segments": w, "straddling": s, "seam_ratio": seam, "limit": limit,
            "met": bool(np.isfinite(seam) and seam <= limit), "boxes": boxes}


def segment_members(layout: SegmentLayout, means: np.ndarray, instance_ids: np.ndarray,
                    tracks: BoxTracks) -> list[np.ndarray]:
    """(N,) bool per segment: the Gaussians of a drive that segment k would
    have on its own (static ones :meth:`~.SegmentLayout.points_for_window`,
    the instances of :meth:`~.SegmentLayout.tracks_of`), e.g. for the content
    statistics of a stylisation per segment."""
    ids = np.asarray(instance_ids).reshape(-1)
    static = ids < 0
    out = []
    for k in range(layout.count):
        mine = np.zeros(len(ids), bool)
        mine[static] = layout.points_for_window(np.asarray(means)[static], k)
        mine |= np.isin(ids, list(layout.tracks_of(tracks, k).tracks))
        out.append(mine)
    return out
