"""Rendering a time-variant scene at any frame index or timestamp, and
writing frame sequences (PNG) and videos (mp4 through cv2.VideoWriter).

The camera at a fractional frame is interpolated between the two nearest
posed frames of the chosen camera (rotation slerp, linear translation); the
boxes come from :meth:`BoxTracks.transforms_at`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError

from .boxes import BoxTracks


def camera_at(rows: Sequence[Mapping[str, Any]], frame: float, camera: str | None = None, scale: float = 1.0):
    """The Camera of ``camera`` (frames.parquet ``camera``; None = the first)
    at a fractional frame index, interpolated between posed frames."""
    from ..evaluation.views import interpolate_pose
    from ..gaussians.camera import Camera

    cams = sorted({str(r["camera"]) for r in rows})
    if not cams:
        raise UserInputError("no frames to take a camera from")
    cam_name = camera if camera is not None else cams[0]
    sel = sorted((r for r in rows if str(r["camera"]) == cam_name), key=lambda r: int(r["frame_index"]))
    if not sel:
        raise UserInputError(f"no frames of camera {cam_name!r} (have {', '.join(cams)})")
    idx = np.array([int(r["frame_index"]) for r in sel], np.float64)
    f = float(frame)
    if f < idx[0] - 1e-9 or f > idx[-1] + 1e-9:
        raise UserInputError(f"frame {frame} is outside the posed frames {int(idx[0])}..{int(idx[-1])} of camera {cam_name}")
    j = int(np.clip(np.searchsorted(idx, f + 1e-9, side="right") - 1, 0, len(sel) - 1))
    cam = Camera.from_row(sel[j])
    if abs(f - idx[j]) > 1e-9 and j + 1 < len(sel):
        nxt = Camera.from_row(sel[j + 1])
        cam.cam_to_world = interpolate_pose(cam.cam_to_world, nxt.cam_to_world, (f - idx[j]) / (idx[j + 1] - idx[j]))
        cam.frame_id = None
    cam.frame_index = int(round(f)) if abs(f - round(f)) < 1e-9 else None
    return cam.scaled(scale) if scale != 1.0 else cam


@dataclass
class FrameRender:
    frame: float
    rgb: np.ndarray  # (H, W, 3) float32
    depth: np.ndarray  # (H, W)
    alpha: np.ndarray  # (H, W)
    camera: Any
    transforms: dict[int, np.ndarray]


def render_at(gaussians, tracks: BoxTracks, camera, frame: float, **render_kwargs: Any) -> FrameRender:
    """Render static + dynamic Gaussians with the boxes of ``frame``."""
    import torch

    from ..gaussians.render import render

    tf = tracks.transforms_at(frame)
    with torch.no_grad():
        res = render(gaussians, camera, instance_transforms=tf, **render_kwargs)
    return FrameRender(frame, res.rgb.clamp(0, 1).cpu().numpy(), res.depth.cpu().numpy(), res.alpha.cpu().numpy(),
                       camera, tf)


def render_sequence(gaussians, tracks: BoxTracks, rows: Sequence[Mapping[str, Any]], frames: Sequence[float],
                    out_dir: str | Path, *, camera: str | None = None, scale: float = 1.0, depth: bool = False,
                    progress: Callable[[float, str], None] | None = None, far: float | None = None,
                    **render_kwargs: Any) -> list[Path]:
    """PNG per frame (``frame_000123.png``, fractional frames ``frame_000123.50.png``)
    into ``out_dir``; with ``depth`` also ``.depth.npy``. ``gaussians`` is a
    GaussianTensors, or a spatially indexed GaussianStore from which each
    frame reads only what its camera can see (:func:`~fpgs_flow.gaussians.visible.view_source`:
    the same images, without holding the whole drive). ``far`` (metres,
    None: no limit) is the far plane of every frame, on the read and in
    the render (:mod:`fpgs_flow.gaussians.far`). Returns the PNG paths."""
    from ..evaluation.views import write_rgb_png
    from ..gaussians.visible import view_source

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seen_by = view_source(gaussians, far=far)
    paths = []
    for i, f in enumerate(frames):
        cam = camera_at(rows, f, camera, scale)
        fr = render_at(seen_by(cam), tracks, cam, f, far=far, **render_kwargs)
        name = f"frame_{int(f):06d}" + ("" if float(f).is_integer() else f"{f - int(f):.2f}"[1:])
        write_rgb_png(out / f"{name}.png", fr.rgb)
        if depth:
            np.save(out / f"{name}.depth.npy", fr.depth.astype(np.float32))
        paths.append(out / f"{name}.png")
        if progress is not None:
            progress((i + 1) / len(frames), f"rendered frame {f} ({i + 1}/{len(frames)})")
    return paths


def write_video(images: Sequence[str | Path], path: str | Path, fps: float = 10.0) -> Path:
    """mp4 (codec mp4v) of PNG files, all of one size."""
    import cv2

    if not images:
        raise UserInputError(f"{path}: no frames to write")
    first = cv2.imread(str(images[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise FileNotFoundError(f"cannot read frame {images[0]}")
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise UserInputError(f"{path}: OpenCV cannot open an mp4 writer")
    try:
        for p in images:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None or img.shape[:2] != (h, w):
                raise UserInputError(f"{p}: unreadable or not {w}x{h} like the first frame")
            writer.write(img)
    finally:
        writer.release()
    return Path(path)
