"""Rendering view by view from a spatially indexed store gives the images of
the whole scene, reading only what each view can reach."""

from __future__ import annotations

import numpy as np

from fpgs_flow.evaluation.views import ViewSpec, read_rgb_float, render_view_set
from fpgs_flow.gaussians.spatial import sort_spatially
from fpgs_flow.gaussians.store import GaussianStore
from support.walls import long_wall, wall_cameras


def test_streamed_render_equals_whole_scene_render(tmp_path):
    g, _ = long_wall()
    g.to_store(tmp_path / "scene", chunk_rows=64)
    indexed = sort_spatially(GaussianStore.open(tmp_path / "scene"), tmp_path / "indexed",
                             block_of=lambda m: (m[:, 0] > 0).astype(np.int32))
    views = [ViewSpec(f"v{i}", "test", cam) for i, cam in enumerate(wall_cameras())]
    whole = render_view_set(g, views, tmp_path / "whole", render_latents=False)
    streamed = render_view_set(indexed, views, tmp_path / "streamed", render_latents=False)
    for a, b in zip(whole, streamed):
        np.testing.assert_allclose(read_rgb_float(tmp_path / "streamed" / b["image"]),
                                   read_rgb_float(tmp_path / "whole" / a["image"]), atol=1 / 255 + 1e-6)
        np.testing.assert_allclose(np.load(tmp_path / "streamed" / b["alpha"]), np.load(tmp_path / "whole" / a["alpha"]),
                                   atol=1e-5)
        scene_bytes = indexed.n * 4 * (3 + 4 + 3 + 1 + 3 + 0 + 1 + 1)  # every render field of every row
        assert b["bytes_read"] < scene_bytes  # a view of part of the wall reads part of it
        assert b["bytes_read"] <= 3 * b["bytes_drawn"]
