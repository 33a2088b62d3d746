"""The opening view of a scene (the view ``fpgs-flow view`` opens on) and a
CPU still of it for the report.

The opening camera stands above and behind the centre of the scene's ground
content, looking down at it (:data:`OVERVIEW_ELEVATION_DEG`), as near as it
can while the content's box is in the frame. The ground content is chosen by
geometry alone (a scene imported from elsewhere has no labels): the
Gaussians within the capture's size (the diagonal of its cameras' box) of
their nearest camera, between robust quantiles, and the camera paths
themselves. A sky shell or far background placed well beyond the cameras
(the surfel scene's sky discs 20 km away, reconstruct's sphere of sky points
around the scene) is left out, so the camera stands inside it, above the
capture's own camera paths, and the still shows the scene, not the sky.
"Up" and "behind" come from the capture's cameras when there are some (the
normal of their level right axes, their mean heading), else world +Z;
without cameras the bounds are the 5-95 % quantiles of every Gaussian.

The viewer and the report frame from the same points, the static Gaussians
of the scene that are not nearly transparent (about one in k of a big scene,
picked by position, so the same whatever the store's row order), and the
same cameras (the dataset manifest's), so a new viewer tab opens at the still.

The still never loads a whole large store: it streams the store in chunks
and keeps the ``max_gaussians`` Gaussians in view that look largest from the
camera (opacity times projected area, the viewer budget's measure), rendered
at SH degree 0; those out of view cannot reach a pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..gaussians.camera import Camera
from ..gaussians.layout import DEFAULT_CHUNK_ROWS

#: Gaussians the report's still renders at most (about 12 MB of fields)
STILL_MAX_GAUSSIANS = 200_000
#: the overview camera's look-down angle above the horizon, degrees
OVERVIEW_ELEVATION_DEG = 40.0
#: and its horizontal field of view
OVERVIEW_FOV_X_DEG = 60.0
#: points the framing looks at, at most (about one in k of a bigger scene)
FRAMING_MAX_POINTS = 1_000_000
#: Gaussians more transparent than this do not count for the framing
FRAMING_MIN_OPACITY = 0.1
#: the ground content's bounds: these quantiles of its positions per axis
GROUND_QUANTILE = 0.02
_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc")


def means_bounds(means: np.ndarray, quantile: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (low, high) of the positions between the ``quantile`` and
    1 - ``quantile`` quantiles: a few percent of far Gaussians (floaters) do
    not push the view back. (A sky shell can be far more than that: with
    cameras, :func:`ground_box` leaves it out.)"""
    xyz = np.asarray(means, np.float64).reshape(-1, 3)
    if len(xyz) == 0:
        return np.zeros(3), np.zeros(3)
    return np.quantile(xyz, quantile, axis=0), np.quantile(xyz, 1.0 - quantile, axis=0)


def scene_axes(cam_to_worlds: Sequence[np.ndarray] | np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(up, forward) of a capture from its OpenCV camera-to-world matrices.
    Up: cameras are held level (no roll), so their right axes (+X) lie in
    the horizontal plane; up is its normal when the cameras face several
    headings, else their mean up axis (-Y; pitched cameras tilt it). Forward:
    the mean viewing direction (+Z) made horizontal, None when the cameras
    face every way (it averages out). World +Z and None without cameras."""
    mats = np.asarray(cam_to_worlds if cam_to_worlds is not None else np.zeros((0, 4, 4)), np.float64).reshape(-1, 4, 4)
    mean_up = -mats[:, :3, 1].mean(0) if len(mats) else np.zeros(3)
    if np.linalg.norm(mean_up) < 1e-6:
        return np.array([0.0, 0.0, 1.0]), None
    right = mats[:, :3, 0]
    evals, evecs = np.linalg.eigh(right.T @ right)  # ascending
    up = evecs[:, 0] if evals[1] > 10 * evals[0] + 1e-9 * len(mats) else mean_up
    up = up * np.sign(up @ mean_up) / np.linalg.norm(up)
    fwd = mats[:, :3, 2].mean(0)
    fwd -= up * (fwd @ up)
    return up, (fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 0.2 else None)


def overview_camera(means_bounds: tuple[Sequence[float], Sequence[float]], width: int, height: int, *,
                    up: Sequence[float] = (0.0, 0.0, 1.0), forward: Sequence[float] | None = None,
                    fov_x_deg: float = OVERVIEW_FOV_X_DEG, elevation_deg: float = OVERVIEW_ELEVATION_DEG) -> Camera:
    """:func:`box_camera` of the axis-aligned box ``means_bounds`` (low, high corners)."""
    lo, hi = (np.asarray(b, np.float64).reshape(3) for b in means_bounds)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return box_camera(corners, width, height, up=up, forward=forward, fov_x_deg=fov_x_deg, elevation_deg=elevation_deg)


def box_camera(corners: np.ndarray, width: int, height: int, *, up: Sequence[float] = (0.0, 0.0, 1.0),
               forward: Sequence[float] | None = None, fov_x_deg: float = OVERVIEW_FOV_X_DEG,
               elevation_deg: float = OVERVIEW_ELEVATION_DEG, margin: float = 0.04,
               above: float | None = None) -> Camera:
    """The camera above and behind the centre of a box (its eight ``corners``),
    looking at it along ``forward`` (default: the world axis most
    perpendicular to ``up``) tilted ``elevation_deg`` down, at the nearest
    distance where the corners are in the image, ``margin`` of its half-width
    and half-height inside its edges (the box fills the frame), and farther
    back along the same line where needed to stand ``above`` that height
    (along ``up``: the capture's highest camera)."""
    corners = np.asarray(corners, np.float64).reshape(-1, 3)
    centre = corners.mean(0)
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    if forward is None:
        forward = np.eye(3)[int(np.argmin(np.abs(u)))]
    f = np.asarray(forward, np.float64) - u * (np.asarray(forward, np.float64) @ u)
    f /= np.linalg.norm(f)
    e = np.deg2rad(elevation_deg)
    back = -np.cos(e) * f + np.sin(e) * u  # from the centre towards the eye
    probe = Camera.look_at(centre + back, centre, up=u, width=width, height=height, fov_x_deg=fov_x_deg)
    rot = probe.cam_to_world[:3, :3]  # its axes do not depend on the distance
    cx, cy, cz = ((corners - centre) @ rot).T  # camera axes of each corner, relative to the centre
    tan_x = (1 - margin) * probe.cx / probe.fx
    tan_y = (1 - margin) * probe.cy / probe.fy
    # a corner is in the image when its depth (cz + dist) >= |cx| / tan_x and >= |cy| / tan_y
    dist = max(float(np.max(np.maximum(np.abs(cx) / tan_x, np.abs(cy) / tan_y) - cz)), 1e-3)
    if above is not None and elevation_deg > 0:
        dist = max(dist, 1.05 * (above - centre @ u) / np.sin(e))
    return Camera.look_at(centre + dist * back, centre, up=u, width=width, height=height, fov_x_deg=fov_x_deg)


def framing_points(source, rows: int = DEFAULT_CHUNK_ROWS, max_points: int = FRAMING_MAX_POINTS) -> np.ndarray:
    """Positions (float64) of the static Gaussians of ``source`` (a Gaussian
    store or the viewer's .ply source: anything with ``n`` and ``iter_chunks``)
    at least :data:`FRAMING_MIN_OPACITY` opaque, streamed; of a scene with more
    than ``max_points`` rows, about one in k, picked by a hash of the position
    (the same Gaussians whatever their order in the store)."""
    stride = max(1, -(-int(source.n) // max_points))
    min_logit = float(np.log(FRAMING_MIN_OPACITY / (1 - FRAMING_MIN_OPACITY)))
    out = []
    for _start, _stop, c in source.iter_chunks(["means", "opacity_logits", "instance_id"], rows):
        means = np.ascontiguousarray(c["means"], np.float32).reshape(-1, 3)
        keep = (np.asarray(c["instance_id"]).reshape(-1) < 0) & (np.asarray(c["opacity_logits"]).reshape(-1) >= min_logit)
        if stride > 1:
            keep &= _position_hash(means) % np.uint64(stride) == 0
        out.append(means[keep].astype(np.float64))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _position_hash(means: np.ndarray) -> np.ndarray:
    """A 64-bit mix of the float32 bits of each position (multiply-xorshift)."""
    bits = means.view(np.uint32).astype(np.uint64)
    h = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) \
        ^ bits[:, 2] * np.uint64(0x165667B19E3779F9)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    return h ^ (h >> np.uint64(32))


def ground_box(points: np.ndarray, camera_centres: np.ndarray, up: Sequence[float],
               forward: Sequence[float] | None = None) -> np.ndarray:
    """The eight corners of a scene's ground content (see the module
    docstring), a box level with ``up`` (square to ``forward`` when given,
    the direction it will be seen along): the points within the capture's
    size (its cameras' diagonal, at least 4x the distance holding the nearest
    5 % of the points) of their nearest camera, and over the cameras' region
    on the ground (their box widened by a tenth of the capture's size, at
    least twice that nearest-5 % distance); their :data:`GROUND_QUANTILE`
    quantiles along the ground axes and up. With almost nothing there, those
    of the points near the cameras; with nothing near them, their own box."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    cams = np.asarray(camera_centres, np.float64).reshape(-1, 3)
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    e1 = np.cross(u, np.eye(3)[int(np.argmin(np.abs(u)))]) if forward is None else np.asarray(forward, np.float64)
    e1 = e1 - u * (e1 @ u)
    e1 /= np.linalg.norm(e1)
    axes = np.stack([e1, np.cross(u, e1), u], axis=1)  # columns: two ground axes and up
    local, cams_local = pts @ axes, cams @ axes
    size = float(np.linalg.norm(cams.max(0) - cams.min(0)))
    dist = cKDTree(cams).query(pts)[0] if len(pts) else np.zeros(0)
    nearest = float(np.quantile(dist, 0.05)) if len(pts) else 0.0
    near = dist <= max(size, 4.0 * nearest, 1e-6)
    widen = max(0.1 * size, 2.0 * nearest)
    lo_c, hi_c = cams_local.min(0), cams_local.max(0)
    over = near & np.all((local[:, :2] >= lo_c[:2] - widen) & (local[:, :2] <= hi_c[:2] + widen), axis=1)
    for sel in (over, near):
        if sel.sum() >= max(16, 0.001 * len(pts)):
            lo, hi = np.quantile(local[sel], GROUND_QUANTILE, axis=0), np.quantile(local[sel], 1.0 - GROUND_QUANTILE, axis=0)
            break
    else:  # nothing near the cameras: their own box
        lo, hi = lo_c, hi_c
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return box @ axes.T


def opening_view(points: np.ndarray, cam_to_worlds: Sequence[np.ndarray] | np.ndarray | None, width: int,
                 height: int) -> tuple[Camera, np.ndarray]:
    """The opening view of a scene, from :func:`framing_points` of it and the
    capture's OpenCV camera-to-world matrices (None: no cameras): the
    :func:`box_camera` of its :func:`ground_box` (without cameras, of the
    :func:`means_bounds` of the points), axes from :func:`scene_axes`; and
    the point it looks at (the box's centre, which the viewer orbits about).
    The viewer and the report's still both use it."""
    mats = None if cam_to_worlds is None else np.asarray(cam_to_worlds, np.float64).reshape(-1, 4, 4)
    up, forward = scene_axes(mats)
    if mats is None or len(mats) == 0:
        lo, hi = means_bounds(points)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    else:
        corners = ground_box(points, mats[:, :3, 3], up, forward)
    above = None if mats is None or len(mats) == 0 else float(np.max(mats[:, :3, 3] @ up))
    return box_camera(corners, width, height, up=up, forward=forward, above=above), corners.mean(0)


def important_gaussians(store, max_gaussians: int = STILL_MAX_GAUSSIANS, rows: int = DEFAULT_CHUNK_ROWS,
                        camera: Camera | None = None) -> tuple[dict[str, np.ndarray], int]:
    """The ``max_gaussians`` most important static Gaussians of a store (their
    fields, in store order), streamed chunk by chunk; and how many static
    Gaussians there were. Without ``camera``: opacity x volume. With it: only
    those that may reach its image (their 3-sigma box meets its frustum),
    ranked by opacity x projected area from it (the viewer budget's measure).
    Instance Gaussians (4D) are left out: without their boxes they have no
    place in the world."""
    from ..gaussians.spatial import boxes_in_frustum, frustum_planes, gaussian_extent

    planes = None if camera is None else frustum_planes(camera)
    kept: dict[str, np.ndarray] | None = None
    total = 0
    for start, _stop, c in store.iter_chunks([*_FIELDS, "instance_id"], rows):  # instance_id: a core field
        sel = c.pop("instance_id") < 0
        total += int(sel.sum())
        if planes is not None:
            sel &= boxes_in_frustum(*gaussian_extent(c["means"], c["log_scales"]), planes)
        c = {k: v[sel] for k, v in c.items()}
        c["_row"] = np.flatnonzero(sel) + start
        c["_score"] = _importance(c, camera)
        kept = c if kept is None else {k: np.concatenate([kept[k], c[k]]) for k in kept}
        if len(kept["_score"]) > max_gaussians:
            top = np.argpartition(-kept["_score"], max_gaussians - 1)[:max_gaussians]
            kept = {k: v[np.sort(top)] for k, v in kept.items()}
    if kept is None:  # an empty store
        return {k: np.zeros((0, *store.field_spec(k)[0]), np.float32) for k in _FIELDS}, 0
    order = np.argsort(kept["_row"], kind="stable")
    return {k: kept[k][order] for k in _FIELDS}, total


def _importance(c: dict[str, np.ndarray], camera: Camera | None) -> np.ndarray:
    log_s = c["log_scales"].astype(np.float64)
    alpha = 1 / (1 + np.exp(-c["opacity_logits"].astype(np.float64).reshape(-1)))
    if camera is None:
        return np.exp(log_s.sum(1)) * alpha
    two_largest = np.sort(log_s, axis=1)[:, 1:].sum(1)
    d2 = ((c["means"].astype(np.float64) - camera.center) ** 2).sum(1)
    return np.exp(two_largest) / np.maximum(d2, 1e-12) * alpha


def render_overview_still(store, path: str | Path, *, width: int = 960, height: int = 540,
                          max_gaussians: int = STILL_MAX_GAUSSIANS,
                          cam_to_worlds: Sequence[np.ndarray] | np.ndarray | None = None) -> dict[str, Any]:
    """Render the opening view (:func:`opening_view`) of a Gaussian store
    (``GaussianStore``) on CPU at SH degree 0 into the PNG ``path``; the
    capture's cameras give its framing and axes. Returns what was rendered."""
    import torch

    from ..gaussians.render import render
    from ..gaussians.tensors import GaussianTensors
    from .views import write_rgb_png

    cam, _ = opening_view(framing_points(store), cam_to_worlds, width, height)
    data, total = important_gaussians(store, max_gaussians, camera=cam)
    if total == 0:
        raise ValueError(f"{store.path}: no static Gaussians to render an overview of")
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    g = GaussianTensors(t(data["means"]), t(data["quats"]), t(data["log_scales"]), t(data["opacity_logits"]),
                        t(data["sh_dc"])[:, None, :])
    with torch.no_grad():
        res = render(g, cam, sh_degree=0, backend="cpu")
    write_rgb_png(Path(path), res.rgb.clamp(0, 1).numpy())
    return {"gaussians": g.n, "static_gaussians": total, "width": width, "height": height,
            "eye": [round(float(x), 4) for x in cam.center]}
