"""The opening view (issue 38 item 1): at city scale the report's still and the viewer's first camera
framed the bounds of everything, a sky shell included, so the camera stood outside the sky and the
still showed a ring of sky. On a small town built here with a sky shell far around it (the sphere of
sky points of ``recon.init.add_sky_points``, or the surfel scene's sky discs kilometres away), the
opening camera is inside the sky and above the capture's camera paths, and a render of the still,
from a store coloured by label, is mostly town, not sky. No labels are read to choose it: the
colours only measure the result."""

from __future__ import annotations

import contextlib
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fpgs_flow.evaluation.overview import (
    framing_points,
    important_gaussians,
    means_bounds,
    opening_view,
    overview_camera,
    render_overview_still,
    scene_axes,
)
from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.layout import SH_C0
from fpgs_flow.gaussians.tensors import GaussianTensors

GROUND, BUILDING, SKY = (0.0, 0.8, 0.0), (0.9, 0.0, 0.0), (0.0, 0.0, 1.0)  # label colours, told apart by channel


def _town(sky: str, seed: int = 0) -> tuple[GaussianTensors, np.ndarray, float]:
    """A 60 m town (16 buildings on the ground, the land around it out to 90 m: about 16k Gaussians), 40 orbit and street
    cameras, and a sky: ``sphere`` (30k big Gaussians on a sphere of 3x the capture's extent beyond
    the farthest point, as reconstruct's sky points) or ``discs`` (30k discs 20 km away along rays
    above the horizon, as the surfel scene's). Returns the Gaussians, the cameras' camera-to-world
    matrices and the sky's distance from the town's centre."""
    rng = np.random.default_rng(seed)
    parts = []  # (means, sigma, colour)
    g = np.stack(np.meshgrid(np.linspace(-30, 30, 80), np.linspace(-30, 30, 80)), -1).reshape(-1, 2)
    parts.append((np.c_[g, np.zeros(len(g))], 0.6, GROUND))
    g = np.stack(np.meshgrid(np.linspace(-90, 90, 61), np.linspace(-90, 90, 61)), -1).reshape(-1, 2)
    g = g[np.abs(g).max(1) > 30]  # the land around the town, as far as the cameras saw it, coarser
    parts.append((np.c_[g, np.zeros(len(g))], 2.4, GROUND))
    for cx in (-21, -7, 7, 21):
        for cy in (-21, -7, 7, 21):
            h = rng.uniform(6, 14)
            pts = rng.uniform([-4, -4, 0], [4, 4, h], (400, 3))
            side = rng.integers(0, 3, 400)  # onto a wall or the roof
            pts[side == 0, 0] = np.sign(pts[side == 0, 0]) * 4
            pts[side == 1, 1] = np.sign(pts[side == 1, 1]) * 4
            pts[side == 2, 2] = h
            parts.append((pts + [cx, cy, 0], 0.7, BUILDING))
    cams = [Camera.look_at([25 * np.cos(a), 25 * np.sin(a), 12], [0, 0, 2], up=(0, 0, 1)).cam_to_world
            for a in np.linspace(0, 2 * np.pi, 24, endpoint=False)]  # an elevated orbit
    cams += [Camera.look_at([x, -14, 1.6], [x + 5, -14, 1.6], up=(0, 0, 1)).cam_to_world
             for x in np.linspace(-28, 20, 16)]  # a street run
    cams = np.stack(cams)
    town = np.concatenate([p[0] for p in parts])
    if sky == "sphere":
        extent = float(np.linalg.norm(cams[:, :3, 3].max(0) - cams[:, :3, 3].min(0))) / 2
        d = rng.normal(size=(30_000, 3))
        radius = 3 * extent + float(np.linalg.norm(town, axis=1).max())
        parts.append((radius * d / np.linalg.norm(d, axis=1, keepdims=True), 2.5, SKY))
    else:
        radius = 20_000.0
        d = rng.normal(size=(30_000, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.05  # above the horizon, as the sky pixels' rays
        parts.append((radius * d / np.linalg.norm(d, axis=1, keepdims=True), 400.0, SKY))
    means = np.concatenate([p[0] for p in parts])
    sigma = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
    rgb = np.concatenate([np.tile(p[2], (len(p[0]), 1)) for p in parts])
    n = len(means)
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    gauss = GaussianTensors(means=f32(means), quats=f32(np.tile([1.0, 0, 0, 0], (n, 1))),
                            log_scales=f32(np.log(np.repeat(sigma[:, None], 3, 1))), opacity_logits=torch.full((n,), 4.0),
                            sh=f32((rgb - 0.5) / SH_C0)[:, None, :])
    return gauss, cams, radius


def _fractions(rgb: np.ndarray) -> tuple[float, float]:
    """(sky, town) shares of the pixels: blue-dominated, and red- or green-dominated."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    sky = (b > 0.25) & (b > 2 * np.maximum(r, g))
    town = (np.maximum(r, g) > 0.25) & (np.maximum(r, g) > 2 * b)
    return float(sky.mean()), float(town.mean())


@pytest.mark.parametrize("sky", ["sphere", "discs"])
def test_the_still_from_the_opening_camera_shows_the_town_not_the_sky(sky, tmp_path):
    from fpgs_flow.evaluation.views import read_rgb_float

    g, cams, sky_radius = _town(sky)
    store = g.to_store(tmp_path / "town", chunk_rows=8192)
    cam, target = opening_view(framing_points(store), cams, 480, 270)
    up = scene_axes(cams)[0]
    assert np.abs(target[:2]).max() < 10  # looking at the town's middle
    assert np.linalg.norm(cam.center) < 0.7 * sky_radius  # inside the sky, not on it
    assert cam.center @ up > (cams[:, :3, 3] @ up).max()  # above the capture's camera paths
    still = tmp_path / "still.png"
    info = render_overview_still(store, still, width=480, height=270, max_gaussians=20_000, cam_to_worlds=cams)
    assert info["eye"] == pytest.approx(cam.center.tolist(), abs=1e-3)  # the still is that camera's
    sky_share, town_share = _fractions(read_rgb_float(still))
    print(f"\n{sky}: eye {np.round(cam.center, 1)}, sky {sky_share:.1%}, town {town_share:.1%} of the still")
    assert sky_share < 0.1 and town_share > 0.6

    # the framing it replaces, the 5-95 % bounds of the most opaque and largest Gaussians, stood
    # outside the sky (its still: a blue ball, no town): this scene shows the defect
    data, _ = important_gaussians(store, 20_000)
    old = overview_camera(means_bounds(data["means"]), 480, 270, up=up, forward=scene_axes(cams)[1])
    assert np.linalg.norm(old.center) > sky_radius


def test_the_opening_camera_ignores_row_order_and_transparent_gaussians(tmp_path):
    """The viewer and the report may read the scene from different stores of the same Gaussians (a
    merged store, the lifted one): the framing takes the same points whatever their order."""
    from fpgs_flow.gaussians.store import GaussianStore

    g, cams, _ = _town("sphere", seed=1)
    a = g.to_store(tmp_path / "a", chunk_rows=4096)
    perm = np.random.default_rng(3).permutation(g.n)
    arrays = {k: v[perm] for k, v in g.to_arrays().items()}
    b = GaussianTensors.from_arrays(arrays).to_store(tmp_path / "b", chunk_rows=5000)
    pa, pb = framing_points(a, max_points=20_000), framing_points(b, max_points=20_000)
    assert 10_000 < len(pa) < 30_000 and len(pa) == len(pb)  # a third of the 46k rows, the same third
    ca, cb = opening_view(pa, cams, 320, 180)[0], opening_view(pb, cams, 320, 180)[0]
    assert np.allclose(ca.cam_to_world, cb.cam_to_world)
    n_before = len(framing_points(GaussianStore.open(tmp_path / "a")))  # every row: under the cap
    arrays["opacity_logits"] = arrays["opacity_logits"].copy()
    arrays["opacity_logits"][: g.n // 2] = -6.0  # nearly transparent: not counted
    c = GaussianTensors.from_arrays(arrays).to_store(tmp_path / "c")
    assert len(framing_points(c)) == n_before - g.n // 2


def test_without_cameras_the_bounds_are_robust_quantiles():
    pts = np.random.default_rng(0).uniform(-1, 1, (1000, 3))
    lo, hi = means_bounds(pts)
    cam = opening_view(pts, None, 320, 180)[0]
    assert np.allclose(cam.cam_to_world, overview_camera((lo, hi), 320, 180).cam_to_world)


def test_the_viewer_opens_a_new_tab_at_the_still(tmp_path):
    """``SceneViewer.open_view`` (the connect callback) puts a client at the
    still's camera, framed (``_frame_opening``, a background thread of the
    viewer) from the whole scene."""
    import threading

    from fpgs_flow.viewer.budget import open_scene, select
    from fpgs_flow.viewer.server import SceneViewer

    g, cams, _ = _town("discs")
    store = g.to_store(tmp_path / "town")
    info = render_overview_still(store, tmp_path / "still.png", width=960, height=540, max_gaussians=5_000,
                                 cam_to_worlds=cams)
    centres = cams[:, :3, 3]
    viewer = SimpleNamespace(content=SimpleNamespace(original=tmp_path / "town"), _c2w=cams, _opening=None,
                             _opening_ready=threading.Event(), rows=select(open_scene(tmp_path / "town"), 20_000, centres))
    camera = SimpleNamespace(position=None, look_at=None, up_direction=None, fov=None, wxyz=None, aspect=960 / 540)
    client = SimpleNamespace(camera=camera, atomic=contextlib.nullcontext)
    SceneViewer._frame_opening(viewer)
    assert viewer._opening_ready.is_set()
    SceneViewer.open_view(viewer, client)
    assert np.allclose(camera.position, info["eye"], atol=1e-3)
    want, target = opening_view(framing_points(store), cams, 960, 540)
    view_dir = np.asarray(camera.look_at) - np.asarray(camera.position)
    assert np.allclose(view_dir / np.linalg.norm(view_dir), want.cam_to_world[:3, 2], atol=1e-6)
    assert np.allclose(camera.up_direction, -want.cam_to_world[:3, 1], atol=1e-6)
    assert camera.fov == pytest.approx(2 * np.arctan(0.5 * 540 / want.fy))
    assert np.allclose(camera.look_at, target, atol=1e-6)  # the client orbits about the framed content's centre


def test_the_camera_stands_above_the_highest_camera_on_the_same_line():
    from fpgs_flow.evaluation.overview import box_camera

    corners = np.array([[x, y, z] for x in (-5, 5) for y in (-5, 5) for z in (0, 2)], float)
    near = box_camera(corners, 320, 180, forward=(1, 0, 0))
    high = box_camera(corners, 320, 180, forward=(1, 0, 0), above=80.0)  # a drone pass far above the box
    assert near.center[2] < 80 <= high.center[2]
    assert np.allclose(near.cam_to_world[:3, :3], high.cam_to_world[:3, :3])  # the same view, from farther back
    centre = corners.mean(0)
    assert np.allclose(np.cross(near.center - centre, high.center - centre), 0, atol=1e-6)
