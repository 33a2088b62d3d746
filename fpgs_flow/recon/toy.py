"""A tiny self-contained scene with an ingest manifest, rendered from known
Gaussians: used by tests and benchmarks of the reconstruction (no dataset
generator needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..data.common import camera_columns
from ..gaussians.camera import Camera
from ..gaussians.render import render
from ..gaussians.layout import SH_C0
from ..gaussians.tensors import GaussianTensors


def toy_scene(n: int = 400, seed: int = 0) -> GaussianTensors:
    """Opaque coloured blobs on a textured ground plane and a wall."""
    g = torch.Generator().manual_seed(seed)
    ground = torch.rand(n // 2, 3, generator=g) * torch.tensor([4.0, 0.0, 4.0]) - torch.tensor([2.0, -1.0, 2.0])
    wall = torch.rand(n - n // 2, 3, generator=g) * torch.tensor([4.0, 2.0, 0.0]) - torch.tensor([2.0, 1.0, -2.0])
    means = torch.cat([ground, wall])
    rgb = torch.rand(n, 3, generator=g) * 0.8 + 0.1
    sh = ((rgb - 0.5) / SH_C0)[:, None, :]
    return GaussianTensors(means=means, quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                           log_scales=torch.full((n, 3), float(np.log(0.12))),
                           opacity_logits=torch.full((n,), 2.0), sh=sh)


def write_toy_manifest(root: str | Path, n_views: int = 12, width: int = 48, height: int = 36, seed: int = 0,
                       n_points: int = 300, test_every: int = 4) -> Path:
    """Render the toy scene from a ring of cameras and write images plus an
    ingest manifest (``root/manifest``); returns the manifest folder."""
    import cv2
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    gt = toy_scene(seed=seed)
    rows = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        eye = [3.5 * np.sin(a), -0.8, -3.5 * np.cos(a)]
        cam = Camera.look_at(eye, [0.0, 0.3, 0.0], width=width, height=height, fov_x_deg=70)
        with torch.no_grad():
            img = render(gt, cam).rgb.clamp(0, 1).numpy()
        name = f"images/v{i:03d}.png"
        cv2.imwrite(str(root / name), cv2.cvtColor((img * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
        rows.append({"frame_id": f"v{i:03d}", "sequence": "seq0", "camera": "cam0", "frame_index": i,
                     "timestamp": float(i), "image_path": name,
                     **camera_columns(width, height, cam.fx, cam.fy, cam.cx, cam.cy, [], cam.cam_to_world),
                     "split": "test" if i % test_every == 0 else "train", "semantic_path": None, "depth_path": None})
    man = root / "manifest"
    man.mkdir(exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), man / "frames.parquet")
    rng = np.random.default_rng(seed)
    idx = rng.choice(gt.n, size=min(n_points, gt.n), replace=False)
    pts = gt.means[idx].numpy().astype(np.float64) + rng.normal(scale=0.05, size=(len(idx), 3))
    col = np.clip((SH_C0 * gt.sh[idx, 0].numpy() + 0.5) * 255, 0, 255).astype(np.uint8)
    pq.write_table(pa.table({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "r": col[:, 0], "g": col[:, 1],
                             "b": col[:, 2], "sequence": ["seq0"] * len(idx)}), man / "points.parquet")
    (man / "dataset.json").write_text(json.dumps({"schema_version": 1, "reader": "colmap", "root": str(root.resolve()),
                                                  "sequences": ["seq0"], "undistorted": True}))
    return man
