"""The spatial order and index of a Gaussian store: Morton codes, the
out-of-core sort, per-row-block bounds and the frustum query."""

from __future__ import annotations

import numpy as np
import pytest

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.spatial import (
    boxes_in_frustum,
    frustum_planes,
    gaussian_extent,
    merge_ranges,
    morton_codes,
    sort_spatially,
)
from fpgs_flow.gaussians.store import GaussianStore


def _scattered_store(path, n=5000, seed=0, chunk_rows=256, shard_rows=1024) -> GaussianStore:
    rng = np.random.default_rng(seed)
    s = GaussianStore.create(path, n, sh_degree=1, chunk_rows=chunk_rows, shard_rows=shard_rows)
    means = rng.uniform([-50, -5, -50], [50, 5, 50], (n, 3)).astype(np.float32)
    s.write_rows(0, {
        "means": means,
        "log_scales": np.log(rng.uniform(0.05, 0.5, (n, 3))).astype(np.float32),
        "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        "opacity_logits": rng.normal(size=n).astype(np.float32),
        "sh_dc": rng.normal(size=(n, 3)).astype(np.float32),
        "sh_rest": rng.normal(size=(n, 3, 3)).astype(np.float32),
        "block_id": (means[:, 0] > 0).astype(np.int32) + 2 * (means[:, 2] > 0).astype(np.int32),
    })
    s.add_field("row_id", (), "int64")
    s.write_rows(0, {"row_id": np.arange(n, dtype=np.int64)})
    return s


def test_morton_codes_interleave_x_then_y_then_z():
    lo, hi = (0, 0, 0), (1, 1, 1)
    step = 1.0 / ((1 << 21) - 1)
    codes = morton_codes(np.array([[step, 0, 0], [0, step, 0], [0, 0, step], [step, step, step]]), lo, hi)
    assert codes.tolist() == [1, 2, 4, 7]
    assert morton_codes(np.array([[1.0, 1.0, 1.0]]), lo, hi)[0] == (1 << 63) - 1


def test_sort_spatially_keeps_every_row_and_orders_blocks(tmp_path):
    src = _scattered_store(tmp_path / "src")
    dst = sort_spatially(src, tmp_path / "dst")
    a, b = src.read(), dst.read()
    order = b["row_id"]
    assert sorted(order.tolist()) == list(range(src.n))  # a permutation
    for name in src.fields:  # every field moved with its row
        np.testing.assert_array_equal(b[name], a[name][order])
    assert np.all(np.diff(b["block_id"]) >= 0)
    # inside a block, consecutive rows are near each other (Z-order locality)
    step = np.linalg.norm(np.diff(b["means"], axis=0), axis=1)[np.diff(b["block_id"]) == 0]
    shuffled = np.linalg.norm(np.diff(a["means"], axis=0), axis=1)
    assert np.median(step) < 0.2 * np.median(shuffled)
    assert dst.attrs["order"] == "block_morton" and dst.row_bounds is not None


def test_row_bounds_hold_every_gaussian(tmp_path):
    dst = sort_spatially(_scattered_store(tmp_path / "src"), tmp_path / "dst")
    b = dst.row_bounds
    rows = b["rows"]
    assert len(b["lo"]) == -(-dst.n // rows)
    for i, (start, stop, c) in enumerate(dst.iter_chunks(["means", "log_scales"], rows)):
        lo, hi = gaussian_extent(c["means"], c["log_scales"])
        assert np.all(lo >= np.asarray(b["lo"][i]) - 1e-9) and np.all(hi <= np.asarray(b["hi"][i]) + 1e-9)
    shards = dst.shard_bounds()
    assert len(shards) == len(dst.shard_ranges())


def _visible(camera: Camera, means: np.ndarray) -> np.ndarray:
    p = (camera.world_to_cam[:3, :3] @ means.T).T + camera.world_to_cam[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * p[:, 0] / z + camera.cx
        v = camera.fy * p[:, 1] / z + camera.cy
    return (z > 0.01) & (u >= 0) & (u <= camera.width) & (v >= 0) & (v <= camera.height)


@pytest.mark.parametrize("seed", range(4))
def test_rows_in_frustum_is_conservative_and_selective(tmp_path, seed):
    dst = sort_spatially(_scattered_store(tmp_path / "src", seed=seed), tmp_path / "dst")
    rng = np.random.default_rng(seed)
    eye = rng.uniform([-40, -2, -40], [40, 2, 40])
    cam = Camera.look_at(eye, eye + np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)]) * 10, width=64, height=48, fov_x_deg=50)
    ranges = dst.rows_in_frustum(cam)
    dst.reset_bytes_read()
    got = dst.read_ranges(ranges, ["row_id", "means"])
    assert dst.bytes_read == got["row_id"].nbytes + got["means"].nbytes
    everything = dst.read(["row_id", "means"])
    seen = set(everything["row_id"][_visible(cam, everything["means"])].tolist())
    assert seen <= set(got["row_id"].tolist())  # nothing the camera sees is left out
    assert sum(b - a for a, b in ranges) < 0.8 * dst.n  # a 50 degree view of a wide scene reads a part


def test_a_shard_cache_reads_what_the_store_reads_and_stays_bounded(tmp_path):
    from fpgs_flow.gaussians.visible import ShardCache, read_view

    dst = sort_spatially(_scattered_store(tmp_path / "src"), tmp_path / "dst")
    one_shard = sum(v.nbytes for v in dst.read(["row_id", "means", "log_scales"], 0, dst.shard_rows).values())
    cache = ShardCache(dst, max_bytes=2 * one_shard)  # two of the five shards: views evict
    views = ShardCache(dst)
    rng = np.random.default_rng(0)
    for _ in range(6):
        eye = rng.uniform([-40, -2, -40], [40, 2, 40])
        cam = Camera.look_at(eye, eye + np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)]) * 10, width=64,
                             height=48, fov_x_deg=50)
        ranges = dst.rows_in_frustum(cam)
        want = dst.read_ranges(ranges, ["row_id", "means", "log_scales"])
        got = cache.read_ranges(ranges, ["row_id", "means", "log_scales"])
        assert all(np.array_equal(want[k], got[k]) for k in want)
        assert cache._bytes <= 2 * one_shard
        culled = read_view(dst, cam)
        blocks = read_view(dst, cam, cache=views, per_gaussian=False)
        # whole blocks: every row the per-Gaussian test keeps, in the same order, and no row outside the blocks
        assert np.isin(culled.rows, blocks.rows).all() and np.array_equal(np.sort(blocks.rows), blocks.rows)
        assert len(blocks.rows) == sum(b - a for a, b in ranges)


def test_store_without_index_returns_all_rows(tmp_path):
    s = _scattered_store(tmp_path / "s", n=300)
    assert s.row_bounds is None
    assert s.rows_in_frustum(Camera.look_at((0, 0, -80), (0, 0, 0))) == [(0, 300)]


def test_index_dropped_when_geometry_changes_and_kept_by_plain_copies(tmp_path):
    dst = sort_spatially(_scattered_store(tmp_path / "src", n=800), tmp_path / "dst")
    kept = dst.copy_to(tmp_path / "copy")
    assert kept.row_bounds == dst.row_bounds
    recoloured = dst.copy_to(tmp_path / "recol", overrides={"sh_dc": np.zeros((800, 3), np.float32)})
    assert recoloured.row_bounds == dst.row_bounds
    moved = dst.copy_to(tmp_path / "moved", overrides={"means": np.zeros((800, 3), np.float32)})
    assert moved.row_bounds is None
    cropped = dst.crop_to(tmp_path / "crop", (-10, -10, -10), (10, 10, 10))
    assert cropped.row_bounds is None  # rows shifted: the boxes would name the wrong rows
    w = GaussianStore.open(tmp_path / "copy", "r+")
    w.write_rows(0, {"means": np.zeros((1, 3), np.float32)})
    assert GaussianStore.open(tmp_path / "copy").row_bounds is None


def test_frustum_planes_and_ranges_helpers():
    cam = Camera.look_at((0, 0, -10), (0, 0, 0), width=64, height=64, fov_x_deg=60)
    planes = frustum_planes(cam, near=0.5, far=20)
    lo = np.array([[-1, -1, -1], [-1, -1, -30], [30, 30, 30]], float)
    assert boxes_in_frustum(lo, lo + 2, planes).tolist() == [True, False, False]
    assert merge_ranges([(0, 5), (5, 9), (12, 20), (15, 22)]) == [(0, 9), (12, 22)]


def test_boxes_in_frustum_is_the_far_corner_test():
    """The box test is the plane test of each box's corner furthest along the
    plane normal (written as centre and half-size products)."""
    rng = np.random.default_rng(5)
    cam = Camera.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 10.0], width=64, height=48, fov_x_deg=60)
    planes = frustum_planes(cam, 0.1)
    lo = rng.uniform(-30, 30, (20000, 3))
    hi = lo + rng.uniform(0, 5, (20000, 3))
    corner = np.where(planes[None, :, :3] >= 0, hi[:, None, :], lo[:, None, :])
    dist = np.einsum("bpk,pk->bp", corner, planes[:, :3]) + planes[None, :, 3]
    want = np.all(dist >= 0, axis=1)
    got = boxes_in_frustum(lo, hi, planes)
    clear = np.abs(dist).min(axis=1) > 1e-9  # rounding may only decide boxes touching a plane
    assert 0 < want.sum() < len(want) and np.array_equal(got[clear], want[clear])


def test_store_caches_handles_and_sees_added_fields(tmp_path):
    from support.walls import long_wall

    g, _ = long_wall()
    g.to_store(tmp_path / "s", chunk_rows=64)
    st = GaussianStore.open(tmp_path / "s", "r+")
    assert st.array("means") is st.array("means")  # opened once
    assert "extra" not in st.fields
    st.add_field("extra", (2,), "float32")
    assert "extra" in st.fields and st.read(["extra"], 0, 3)["extra"].shape == (3, 2)
