"""The overview viewpoint of a scene (the view ``fpgs-flow view`` opens on)
and a CPU still of it for the report.

The overview camera stands above and behind the scene's centre, looking at
it, far enough back that the scene's bounding sphere fits the horizontal
field of view (seen from above, a street or a town is wider than it is
high on screen). "Up" and "behind" come from the capture's cameras when there are
some (their mean up axis and mean viewing direction), else world +Z.

The still never loads a whole large store: it streams the store in chunks
and keeps the ``max_gaussians`` most important Gaussians (opacity times
volume, the order ``.splat`` files are written in), rendered at SH degree 0.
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
OVERVIEW_ELEVATION_DEG = 30.0
#: and its horizontal field of view
OVERVIEW_FOV_X_DEG = 60.0
_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc")


def means_bounds(means: np.ndarray, quantile: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (low, high) of the positions between the ``quantile`` and
    1 - ``quantile`` quantiles: the far Gaussians of a sky sphere or
    floaters (a few percent of a scene) do not push the view back, and the
    overview camera stays inside the sky."""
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
    """The camera above and behind the centre of ``means_bounds`` (low, high
    corners), looking at it along ``forward`` (default: the world axis most
    perpendicular to ``up``) tilted ``elevation_deg`` down, at the distance
    where the bounds' sphere fits the horizontal field of view."""
    lo, hi = (np.asarray(b, np.float64).reshape(3) for b in means_bounds)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    if forward is None:
        forward = np.eye(3)[int(np.argmin(np.abs(u)))]
    f = np.asarray(forward, np.float64) - u * (np.asarray(forward, np.float64) @ u)
    f /= np.linalg.norm(f)
    dist = radius / np.sin(np.deg2rad(fov_x_deg) / 2)
    e = np.deg2rad(elevation_deg)
    eye = centre + dist * (-np.cos(e) * f + np.sin(e) * u)
    return Camera.look_at(eye, centre, up=u, width=width, height=height, fov_x_deg=fov_x_deg)


def important_gaussians(store, max_gaussians: int = STILL_MAX_GAUSSIANS,
                        rows: int = DEFAULT_CHUNK_ROWS) -> tuple[dict[str, np.ndarray], int]:
    """The ``max_gaussians`` static Gaussians of a store with the largest
    opacity x volume (their fields, in store order), streamed chunk by chunk;
    and how many static Gaussians there were. Instance Gaussians (4D) are
    left out: without their boxes they have no place in the world."""
    kept: dict[str, np.ndarray] | None = None
    total = 0
    for start, _stop, c in store.iter_chunks([*_FIELDS, "instance_id"], rows):  # instance_id: a core field
        sel = c.pop("instance_id") < 0
        c = {k: v[sel] for k, v in c.items()}
        total += int(sel.sum())
        c["_row"] = np.flatnonzero(sel) + start
        c["_score"] = np.exp(c["log_scales"].astype(np.float64).sum(1)) / (1 + np.exp(-c["opacity_logits"].astype(np.float64)))
        kept = c if kept is None else {k: np.concatenate([kept[k], c[k]]) for k in kept}
        if len(kept["_score"]) > max_gaussians:
            top = np.argpartition(-kept["_score"], max_gaussians - 1)[:max_gaussians]
            kept = {k: v[np.sort(top)] for k, v in kept.items()}
    if kept is None:  # an empty store
        return {k: np.zeros((0, *store.field_spec(k)[0]), np.float32) for k in _FIELDS}, 0
    order = np.argsort(kept["_row"], kind="stable")
    return {k: kept[k][order] for k in _FIELDS}, total


def render_overview_still(store, path: str | Path, *, width: int = 960, height: int = 540,
                          max_gaussians: int = STILL_MAX_GAUSSIANS,
                          cam_to_worlds: Sequence[np.ndarray] | np.ndarray | None = None) -> dict[str, Any]:
    """Render the overview of a Gaussian store (``GaussianStore``) on CPU at
    SH degree 0 into the PNG ``path``; the capture's cameras give up and
    forward (see :func:`scene_axes`). Returns what was rendered."""
    import torch

    from ..gaussians.render import render
    from ..gaussians.store import GaussianTensors
    from .views import write_rgb_png

    data, total = important_gaussians(store, max_gaussians)
    if len(data["means"]) == 0:
        raise ValueError(f"{store.path}: no static Gaussians to render an overview of")
    up, forward = scene_axes(cam_to_worlds)
    cam = overview_camera(means_bounds(data["means"]), width, height, up=up, forward=forward)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    g = GaussianTensors(t(data["means"]), t(data["quats"]), t(data["log_scales"]), t(data["opacity_logits"]),
                        t(data["sh_dc"])[:, None, :])
    with torch.no_grad():
        res = render(g, cam, sh_degree=0, backend="cpu")
    write_rgb_png(Path(path), res.rgb.clamp(0, 1).numpy())
    return {"gaussians": g.n, "static_gaussians": total, "width": width, "height": height,
            "eye": [round(float(x), 4) for x in cam.center]}
