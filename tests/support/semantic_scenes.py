"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from fpgs_flow.engine import StageContext
from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.tensors import GaussianTensors
from support.sample_projects import pinhole_row, write_frames_manifest

CLASS_IDS = [11, 21, 26]  # building, vegetation, car


def write_scene_dataset(root, g, cls, cams):
    (root / "images").mkdir(parents=True)
    (root / "semantic").mkdir()
    onehot = torch.nn.functional.one_hot(cls, 3).float()
    pal = np.array([[200, 60, 60], [60, 200, 60], [60, 60, 200]], np.float32) / 255
    rows = []
    for i, cam in enumerate(cams):
        with torch.no_grad():
            r = render(g, cam, features=torch.cat([onehot, torch.from_numpy(pal)[cls]], 1))
        lab = np.array(CLASS_IDS, np.uint8)[r.features[..., :3].argmax(-1).numpy()]
        lab[r.alpha.numpy() < 0.3] = 0
        rgb = (np.clip(r.features[..., 3:].numpy(), 0, 1) * 255).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"{i:03d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(root / "semantic" / f"{i:03d}.png"), lab)
        rows.append(pinhole_row(i, len(cams), f"f{i:03d}", "c", cam.width, cam.height,
                                cam.fx, cam.fy, cam.cx, cam.cy, cam.cam_to_world))
    return write_frames_manifest(root, rows)


def ctx_for(name, params, inputs, out):
    out.mkdir(parents=True)
    return StageContext(stage_name=name, params=params, inputs=inputs, out_dir=out, partition={})


D = 16


def wall_scene(nx=18, ny=12, n_classes=3, seed=0):
    """Gaussians on the plane z = 6 facing the cameras, class = vertical stripe."""
    xs = np.linspace(-3, 3, nx)
    ys = np.linspace(-2, 2, ny)
    X, Y = np.meshgrid(xs, ys)
    n = X.size
    means = np.stack([X.ravel(), Y.ravel(), np.full(n, 6.0)], 1).astype(np.float32)
    cls = np.minimum(((X.ravel() + 3) / 6 * n_classes).astype(int), n_classes - 1)
    spacing = xs[1] - xs[0]
    g = GaussianTensors(
        means=torch.from_numpy(means),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), float(np.log(0.6 * spacing))),
        opacity_logits=torch.full((n,), 2.0),
        sh=torch.zeros(n, 1, 3),
    )
    codes = torch.randn(n_classes, D, generator=torch.Generator().manual_seed(seed))
    return g, torch.from_numpy(cls), codes


def cameras(k=4, w=48, h=36):
    cams = []
    for i in range(k):
        ang = (i - (k - 1) / 2) * 0.12
        eye = [3.0 * np.sin(ang), 0.3 * (i % 2), 6.0 - 6.0 * np.cos(ang)]
        cams.append(Camera.look_at(eye, [0.0, 0.0, 6.0], width=w, height=h, fov_x_deg=70))
    return cams
