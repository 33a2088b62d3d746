"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.tensors import GaussianTensors
from stages.autoencoder import AutoencoderParams, autoencoder
from stages.features import FeaturesParams, features
from support.semantic_scenes import ctx_for, write_scene_dataset


def long_wall(n_x=60, n_y=10):
    """A 24-unit wide wall at z = 6, three class stripes; every camera sees a part."""
    xs, ys = np.linspace(-12, 12, n_x), np.linspace(-2, 2, n_y)
    X, Y = np.meshgrid(xs, ys)
    n = X.size
    # depths jittered: equal depths would be composited in row order, and
    # the index reorders rows
    z = 6.0 + np.random.default_rng(1).uniform(-0.05, 0.05, n)
    means = np.stack([X.ravel(), Y.ravel(), z], 1).astype(np.float32)
    cls = np.minimum(((X.ravel() + 12) / 24 * 3).astype(int), 2)
    g = GaussianTensors(means=torch.from_numpy(means), quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                        log_scales=torch.full((n, 3), float(np.log(0.6 * (xs[1] - xs[0])))),
                        opacity_logits=torch.full((n,), 2.0), sh=torch.zeros(n, 1, 3))
    return g, torch.from_numpy(cls)


def wall_cameras(k=6):
    return [Camera.look_at([x, 0.2 * (i % 2), 0.0], [x, 0.0, 6.0], width=48, height=36, fov_x_deg=60)
            for i, x in enumerate(np.linspace(-9, 9, k))]


@pytest.fixture(scope="module")
def wall_chain(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wall")
    g, cls = long_wall()
    man = write_scene_dataset(tmp / "ds", g, cls, wall_cameras())
    g.to_store(tmp / "scene", chunk_rows=64)
    features(ctx_for("features", FeaturesParams(encoder={"name": "labels"}), {"manifest": man}, tmp / "features"))
    autoencoder(ctx_for("autoencoder", AutoencoderParams(min_steps=100, max_pixels_per_step=1024, pixels_per_frame=1024),
                        {"features": tmp / "features"}, tmp / "ae"))
    return tmp, man
