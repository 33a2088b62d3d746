"""Surfel Gaussians from the synthetic city's ground truth (fpgs_flow/samples/surfels.py,
surfel_scene.py) and the spec of the large town (checked without rendering it)."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData
from scipy.spatial.transform import Rotation

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.layout import SH_C0
from fpgs_flow.gaussians.ply import import_ply, ply_property_names
from fpgs_flow.samples.city import SIZES, TEST_EVERY, city_cameras, orbit_rings
from fpgs_flow.samples.surfel_scene import (
    COUNT_TOLERANCE,
    _pixel_keys,
    heldout_psnr,
    owner_table,
    plan_surfels,
    write_surfel_scene,
)
from fpgs_flow.samples.surfels import SCENE_OPTIONS, dataset_cameras, dataset_frame


@pytest.fixture(scope="module")
def town(tiny_city):
    return tiny_city  # conftest's, generated once per session; read only here


@pytest.fixture(scope="module")
def scene(town, tmp_path_factory):
    out = tmp_path_factory.mktemp("surfels") / "scene.ply"
    return out, write_surfel_scene(town, out, 40_000)


# the tiny town's 14 training views give ~31k-62k discs at 1 px, ~10k-16k at 2 px: these targets
# take every branch of the planner: all views at 1 px / 2 px, fewer views in the gap between the
# two ranges (1 px) and under the coarsest count of all views (4 px)
@pytest.mark.parametrize("target, finest, all_views", [(40_000, 1, True), (12_000, 2, True), (22_000, 1, False),
                                                       (2_000, 4, False)])
def test_count_knob_hits_the_target(town, tmp_path, target, finest, all_views):
    facts = write_surfel_scene(town, tmp_path / "s.ply", target)
    assert abs(facts["gaussians"] - target) <= COUNT_TOLERANCE * target
    assert len(PlyData.read(str(tmp_path / "s.ply"))["vertex"]) == facts["gaussians"]  # the header's count is the rows'
    assert facts["levels_px"][-1] == finest
    assert (facts["views_used"] == facts["train_views"]) == all_views


def test_more_than_the_town_holds_is_one_clear_error(town):
    with pytest.raises(UserInputError, match="at most .* surfels from 14 training views"):
        plan_surfels(town, 10_000_000)


def test_ply_reads_back_into_a_store(scene, tmp_path):
    path, facts = scene
    store = import_ply(path, tmp_path / "store")
    assert store.n == facts["gaussians"] and store.sh_degree == 0
    d = store.read(["means", "opacity_logits", "sh_dc", "log_scales"])
    assert np.isfinite(d["means"]).all() and np.isfinite(d["log_scales"]).all()
    assert np.allclose(1 / (1 + np.exp(-d["opacity_logits"])), 0.9, atol=1e-5)  # opaque discs
    rgb = SH_C0 * d["sh_dc"] + 0.5
    assert rgb.min() >= -1e-5 and rgb.max() <= 1 + 1e-5  # colours of real pixels
    assert list(PlyData.read(str(path))["vertex"].data.dtype.names) == ply_property_names(0, normals=True)


def test_each_disc_is_flat_along_its_normal(scene):
    v = PlyData.read(str(scene[0]))["vertex"].data
    quats = np.stack([v[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    scales = np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1).astype(np.float64))
    normals = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float64)
    rot = Rotation.from_quat(quats[:, [1, 2, 3, 0]]).as_matrix()  # columns: the disc's axes in world
    thin = scales.argmin(1)
    axis = rot[np.arange(len(v)), :, thin]
    assert np.all(np.abs((axis * normals).sum(1)) > 0.999)
    assert np.all(scales.min(1) <= 0.1001 * np.sort(scales, 1)[:, 1])  # 10x thinner than wide (float32 rounding)
    # stretched at most 1 / min_cos along the foreshortened axis: a longer petal smears every other view
    assert np.all(np.sort(scales, 1)[:, 2] <= 1.0001 / SCENE_OPTIONS.min_cos * np.sort(scales, 1)[:, 1])


def test_each_surface_patch_gets_discs_from_one_view(town):
    # overlapping discs of several views on one surface fight in the compositing (the front-most
    # wins whatever its sampling): an ownership cell is kept by one training view only
    cams = dataset_cameras(town, "train")
    frames = lambda i: dataset_frame(town, cams[i])  # noqa: E731
    owners = owner_table(frames, len(cams), SCENE_OPTIONS)
    kept: dict[int, int] = {}
    shared = 0
    for i in range(len(cams)):
        fr = frames(i)
        flat, keys, _ = _pixel_keys(fr, SCENE_OPTIONS)
        mine = np.unique(keys[owners.owned(fr, i, SCENE_OPTIONS).ravel()[flat]])
        shared += sum(kept.get(int(k), i) != i for k in mine)
        kept.update((int(k), i) for k in mine)
    assert len(kept) > 1000 and shared == 0


def test_surfel_scene_renders_a_held_out_view(town, scene):
    r = heldout_psnr(scene[0], town)
    assert set(r["views"]) == {"view_0000.png", "view_0008.png"} and r["gaussians"] == scene[1]["gaussians"]
    # measured 13.8 dB (15.2 / 12.3) at 40k discs: the tiny town's 14 training views are 45 degrees
    # apart on the orbit, so a held-out view sees much that no training view saw; floor well under
    assert r["mean_psnr"] > 11.0
    # a training view is covered by the discs of the views that see it finest: measured 20.5 dB
    own = heldout_psnr(scene[0], town, names=["view_0001.png", "view_0005.png"])
    assert own["mean_psnr"] > 17.0
    assert own["mean_psnr"] > r["mean_psnr"] + 3.0


def test_large_town_spec_without_rendering():
    large, medium = SIZES["large"], SIZES["medium"]
    cams = city_cameras(large, 0)
    assert len(cams) >= 600 and large.width >= 384 and large.height >= 288
    assert all((c.width, c.height) == (large.width, large.height) for c in cams)
    assert large.area >= 4 * medium.area
    assert TEST_EVERY == 8 and len(cams[::TEST_EVERY]) == -(-len(cams) // 8)  # generate_city's split
    centres, _ = orbit_rings(large)
    assert len(centres) >= 4  # several orbit rings, spread over the town
    xs = np.array([c[0] for c in centres])
    assert xs.max() - xs.min() > large.half_extent
    eyes = np.stack([c.cam_to_world[:3, 3] for c in cams])
    street = np.isclose(eyes[:, 2], 2.2)
    assert street.sum() == 4 * len(large.road_positions) * large.n_street  # every road arm driven
    assert np.abs(eyes[:, :2]).max() <= large.half_extent + 5.0  # over the town (edge rings reach 2.7 m past it)
    assert np.abs(eyes[street, :2]).max() <= large.half_extent  # street traversals on the town's roads
