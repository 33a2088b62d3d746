"""The viewer sends a scene in levels: a first one from a quick pass over
the scene, then the rest of the budget in larger levels, most important
first, each once the browser has drawn the one before; a style of the same
geometry recolours the groups already sent."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support.browser import chromium_client, psnr, screenshot, shot_size

TINT = np.float32([1.0, 0.3, 0.2])


def wall(path, n_u: int = 120, n_v: int = 75, tint=None, chunk_rows: int = 512):
    """A wall of ``n_u`` x ``n_v`` Gaussians about z = 0, of varied sizes
    (so importance orders them), as a store; ``tint``: its colours' luminance
    times that tint (a stylised store of the same geometry)."""
    from fpgs_flow.gaussians.store import GaussianStore

    rng = np.random.default_rng(5)
    u, v = np.meshgrid(np.linspace(-1.5, 1.5, n_u), np.linspace(-1.1, 1.1, n_v))
    means = np.stack([u.ravel(), v.ravel(), rng.uniform(-0.05, 0.05, u.size)], 1).astype(np.float32)
    n = len(means)
    rgb = np.stack([0.5 + 0.4 * np.sin(3 * means[:, 0]), 0.5 + 0.4 * np.cos(4 * means[:, 1]),
                    ((np.floor(u.ravel() * 3) + np.floor(v.ravel() * 3)) % 2) * 0.6 + 0.2], 1)
    if tint is not None:
        rgb = np.clip((rgb @ np.float32([0.3, 0.6, 0.1]))[:, None] * tint * 1.2, 0, 1)
    store = GaussianStore.create(path, n, sh_degree=0, chunk_rows=chunk_rows)
    store.write_rows(0, {"means": means, "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                         "log_scales": np.log(rng.uniform(0.014, 0.03, (n, 3))).astype(np.float32),
                         "opacity_logits": rng.uniform(2.0, 5.0, n).astype(np.float32),
                         "sh_dc": ((rgb - 0.5) / 0.28209479177387814).astype(np.float32)})
    return store


def test_levels_are_disjoint_growing_and_ordered_by_importance(tmp_path, monkeypatch):
    from fpgs_flow.viewer import progressive
    from fpgs_flow.viewer.budget import select

    store = wall(tmp_path / "wall")
    monkeypatch.setattr(progressive, "QUICK_PASS_ROWS", 3000)  # 9,000 rows: the quick pass reads every 3rd chunk
    first = progressive.first_level(store, 1000, 6000, None, rows=512)
    assert first.n == 1000 and first.total == 9000
    assert set(np.unique(first.index // 512 % 3)) == {0}
    full = select(store, 6000)
    levels = progressive.refinement_levels(full, first, 6000, factor=2)
    assert [lv.n for lv in levels] == [2000, 3000]  # 2 x the first, then what is left of the budget
    every = np.concatenate([first.index, *(lv.index for lv in levels)])
    assert len(np.unique(every)) == len(every) == 6000  # disjoint, and the budget exactly
    assert all(np.all(np.diff(lv.index) > 0) for lv in levels)  # each ascending by row
    assert set(np.concatenate([lv.index for lv in levels])) <= set(full.index)
    assert levels[0].score.min() >= levels[1].score.max()  # the more important first
    whole = progressive.refinement_levels(select(store, 9000), first, 9000, factor=2)
    assert [lv.n for lv in whole] == [2000, 4000, 2000]
    with pytest.raises(ValueError, match="larger"):
        progressive.refinement_levels(full, first, 6000, factor=1)


@pytest.mark.chromium
def test_browser_draws_every_level_then_the_style_recolours_them(tmp_path):
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.viewer.cameras import ViewerPose, client_pose, move_client
    from fpgs_flow.viewer.discover import local_content
    from fpgs_flow.viewer.server import SceneViewer

    wall(tmp_path / "wall")
    wall(tmp_path / "warm", tint=TINT)
    viewer = SceneViewer(local_content([tmp_path / "wall", tmp_path / "warm"]), port=0, budget=9000, first=1000, factor=2)
    try:
        assert viewer.first_sent.wait(60) and viewer.total == 9000
        assert viewer.rows.n == 1000  # before any tab has drawn it, only the first level is out
        with chromium_client(viewer) as client:
            assert viewer.refined.wait(timeout=300) and viewer.refine_error is None
            assert [p["rows"] for p in viewer.progress] == [1000, 2000, 4000, 2000]
            for before, after in zip(viewer.progress, viewer.progress[1:]):
                assert before["sent_at"] <= before["drawn_at"] <= after["sent_at"] <= after["drawn_at"]
            assert np.array_equal(viewer.rows.index, np.arange(9000))  # the whole budget, each row once
            pose = ViewerPose.of(Camera.look_at((0.3, -0.2, -3.5), (0, 0, 0), width=160, height=120, fov_x_deg=60))
            move_client(client, pose)
            time.sleep(0.5)
            cam = client_pose(client).camera(*shot_size(client))
            cpu = {name: render(GaussianTensors.from_store(path), cam, sh_degree=0, background=(0, 0, 0)).rgb.clamp(0, 1).numpy()
                   for name, path in viewer.content.scenes.items()}
            original = screenshot(client)
            groups = list(viewer._nodes)
            viewer.show("warm")
            # the same splat groups, recoloured: no covariances or centres computed and added again
            assert len(viewer._nodes) == len(groups) == 4 and all(a is b for a, b in zip(viewer._nodes, groups))
            warm = screenshot(client)
            print(f"\nafter 4 levels: {psnr(original, cpu['wall']):.2f} dB to the CPU render; "
                  f"'warm': {psnr(warm, cpu['warm']):.2f} dB to its render, {psnr(warm, cpu['wall']):.2f} dB to the original's")
            assert psnr(original, cpu["wall"]) >= 20 and psnr(warm, cpu["warm"]) >= 20
            assert psnr(warm, cpu["warm"]) > psnr(warm, cpu["wall"]) + 3
    finally:
        viewer.stop()
