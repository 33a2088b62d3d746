"""Training views: cameras and images from an ingest manifest, plus the
initial points, optionally limited to one sequence or a list of frame ids;
and a block's loss masks over its views."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..gaussians.camera import Camera
from ..gaussians.images import load_image


@dataclass
class View:
    camera: Camera
    image: torch.Tensor  # (H, W, 3) float32 in [0, 1]
    frame_id: str
    #: (H, W) float32 loss weights (None: every pixel counts), e.g. a block's
    #: own pixels (:mod:`fpgs_flow.blocks.ownership`)
    loss_mask: torch.Tensor | None = None


def load_views(manifest_dir: str | Path, split: str | None = "train", sequence: str | None = None,
               frame_ids: Sequence[str] | None = None, scale: float = 1.0,
               dataset_root: str | Path | None = None) -> list[View]:
    """Views of one split (None = all), filtered by sequence / frame ids
    (``dataset_root``: the pipeline's, the fallback of the manifest's root)."""
    from ..data.manifest import load_manifest

    m = load_manifest(manifest_dir, dataset_root=dataset_root)
    rows = m.frame_rows(split)
    if sequence is not None:
        rows = [r for r in rows if r["sequence"] == sequence]
    if frame_ids is not None:
        wanted = set(frame_ids)
        rows = [r for r in rows if r["frame_id"] in wanted]
    views = []
    for r in rows:
        cam = Camera.from_row(r)
        if scale != 1.0:
            cam = cam.scaled(scale)
        img = load_image(m.image_file(r), cam, r.get("distortion"), scale)
        views.append(View(cam, torch.from_numpy(img), str(r["frame_id"])))
    return views


def load_points(manifest_dir: str | Path, sequence: str | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(xyz float64 (N,3), rgb uint8 (N,3)) of points.parquet, or None."""
    from ..data.manifest import read_sequence_rows, xyz_rgb

    t = read_sequence_rows(manifest_dir, "points", sequence)
    return None if t is None else xyz_rgb(t)


def load_point_instances(manifest_dir: str | Path, sequence: str | None = None) -> np.ndarray | None:
    """Per-point instance ids of points.parquet (same rows as :func:`load_points`)
    when it has an ``instance_id`` column (a dynamic LiDAR map); else None."""
    import pyarrow.parquet as pq

    from ..data.manifest import sequence_rows

    t = pq.read_table(Path(manifest_dir) / "points.parquet")
    if "instance_id" not in t.column_names:
        return None
    return sequence_rows(t, sequence).column("instance_id").to_numpy(zero_copy_only=False)


def scene_extent(cameras: Sequence[Camera]) -> tuple[np.ndarray, float]:
    """INRIA's normalisation: camera-centre mean and 1.1 x the largest
    distance of a centre from it (never below 1e-3)."""
    centers = np.stack([c.center for c in cameras])
    mid = centers.mean(0)
    radius = float(np.linalg.norm(centers - mid, axis=1).max()) * 1.1 if len(centers) > 1 else 1.0
    return mid, max(radius, 1e-3)


def mask_foreign_pixels(views: Sequence[View], xyz: np.ndarray, own: np.ndarray) -> float:
    """Set every view's loss mask to the pixels that do not show another
    block (nearest initial point not ``own``, i.e. outside the block's
    expanded box; see :mod:`fpgs_flow.blocks.ownership`); returns the masked
    share of all pixels."""
    from ..blocks.ownership import foreign_pixel_mask, point_spacing

    radius = point_spacing(xyz)
    total = masked = 0
    for v in views:
        foreign = foreign_pixel_mask(v.camera, xyz, own, radius)
        v.loss_mask = torch.from_numpy((~foreign).astype(np.float32))
        total += foreign.size
        masked += int(foreign.sum())
    return masked / max(total, 1)
