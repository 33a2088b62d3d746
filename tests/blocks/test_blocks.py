"""Block partitioning and merge on small synthetic layouts."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fpgs_flow.blocks.manifest import read_blocks, write_blocks
from fpgs_flow.blocks.merge import merge_block_stores
from fpgs_flow.blocks.partition import image_coverage, partition_scene
from fpgs_flow.engine import StageContext


def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """OpenCV camera-to-world (+Z forward, +Y down) looking from eye to target."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def street_cameras(rng, n=60, extent=40.0):
    """Cameras at 1.6 m height over a square town, looking horizontally."""
    eyes = np.column_stack([rng.uniform(-extent, extent, (n, 2)), np.full(n, 1.6)])
    yaw = rng.uniform(0, 2 * np.pi, n)
    targets = eyes + np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)])
    return np.stack([look_at(e, t) for e, t in zip(eyes, targets)])


INTR = [100.0, 100.0, 64.0, 48.0, 128, 96]


def test_far_background_points_do_not_size_the_blocks():
    """A few distant points (2 % here, like the synthetic city's far
    background) must not stretch the edge blocks: each block's expanded
    region then holds a part of the town, not all of it."""
    rng = np.random.default_rng(3)
    c2w = street_cameras(rng, extent=30.0)
    town = np.column_stack([rng.uniform(-30, 30, (4900, 2)), rng.uniform(0, 15, 4900)])
    far = np.column_stack([rng.uniform(-1, 1, (100, 2)) * 400.0, np.zeros(100)])
    ids = [f"f{i:03d}" for i in range(len(c2w))]
    layout = partition_scene(c2w, ids, np.tile(INTR, (len(c2w), 1)), np.concatenate([town, far]), grid=(2, 2))
    g = layout.frame.to_ground(town)[:, :2]
    for b in layout.blocks:
        share = np.all((g >= b.expanded_min) & (g <= b.expanded_max), axis=1).mean()
        assert 0.15 < share < 0.6, (b.block_id, share)
        assert np.all(b.expanded_max - b.expanded_min < 60.0)
    # the far points still belong to a core each (outer cores are unbounded)
    assert np.bincount(layout.assign_core(far), minlength=4).sum() == len(far)


def test_cores_tile_the_plane_and_cameras_are_covered():
    rng = np.random.default_rng(0)
    c2w = street_cameras(rng)
    pts = np.column_stack([rng.uniform(-45, 45, (3000, 2)), rng.uniform(0, 15, 3000)])
    ids = [f"f{i:03d}" for i in range(len(c2w))]
    layout = partition_scene(c2w, ids, np.tile(INTR, (len(c2w), 1)), pts, grid=(2, 2))
    assert len(layout.blocks) == 4
    assert np.allclose(layout.frame.up, [0, 0, 1], atol=1e-9)

    # every point of the plane (even far outside the data) is in exactly one core
    probe = np.column_stack([rng.uniform(-500, 500, (20000, 2)), np.zeros(20000)])
    owner = layout.assign_core(probe)
    g = layout.frame.to_ground(probe)[:, :2]
    inside = np.stack([np.all((g >= b.core_min) & (g < b.core_max), axis=1) for b in layout.blocks], axis=1)
    assert np.all(inside.sum(axis=1) == 1)
    assert np.array_equal(np.argmax(inside, axis=1), owner)

    # every camera is in at least one block, and always in its own core's block
    core = layout.assign_core(c2w[:, :3, 3])
    for i, fid in enumerate(ids):
        assert fid in layout.blocks[core[i]].frame_ids
    # quantile edges balance cameras across cores
    counts = np.bincount(core, minlength=4)
    assert counts.min() >= len(c2w) // 4 - 2
    # expanded regions really are larger than the cores they hold
    for b in layout.blocks:
        assert b.by_location >= counts[b.index]
        assert b.n_points > 0


def test_visibility_adds_cameras_that_look_into_a_block():
    rng = np.random.default_rng(1)
    c2w = street_cameras(rng, n=40, extent=20.0)
    far_eye = np.array([60.0, 0.0, 1.6])
    toward = look_at(far_eye, [10.0, 0.0, 5.0])
    away = look_at(far_eye, [120.0, 0.0, 1.6])
    all_c2w = np.concatenate([c2w, toward[None], away[None]])
    ids = [f"f{i:03d}" for i in range(len(c2w))] + ["toward", "away"]
    pts = np.column_stack([rng.uniform(-22, 22, (500, 2)), rng.uniform(0, 20, 500)])
    layout = partition_scene(all_c2w, ids, np.tile(INTR, (len(all_c2w), 1)), pts, grid=(2, 1),
                             visibility_threshold=0.25)
    # the far cameras stand in the +u block's core (outer edge unbounded) ...
    owner = layout.assign_core(all_c2w[-2:, :3, 3])
    assert owner[0] == owner[1]
    other = layout.blocks[1 - owner[0]]
    # ... the one looking back over the town sees the other block's box, the other does not
    assert "toward" in other.frame_ids and "away" not in other.frame_ids
    assert other.by_visibility >= 1


def test_image_coverage_of_a_box_straight_ahead():
    from fpgs_flow.blocks.partition import estimate_ground_frame

    c2w = look_at([0, 0, 1], [10, 0, 1])
    frame = estimate_ground_frame(c2w[None], up=(0, 0, 1))
    g_min = frame.to_ground(np.array([[5.0, -100.0, -100.0]]))[0]
    g_max = frame.to_ground(np.array([[6.0, 100.0, 100.0]]))[0]
    lo, hi = np.minimum(g_min, g_max), np.maximum(g_min, g_max)
    assert image_coverage(lo, hi, frame, c2w, *INTR) == pytest.approx(1.0)
    behind = look_at([0, 0, 1], [-10, 0, 1])
    assert image_coverage(lo, hi, frame, behind, *INTR) == 0.0


def test_blocks_manifest_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    c2w = street_cameras(rng, n=30)
    layout = partition_scene(c2w, [str(i) for i in range(30)], np.tile(INTR, (30, 1)), None, grid=(3, 2))
    write_blocks(layout, tmp_path / "blocks")
    back = read_blocks(tmp_path / "blocks")
    assert [b.frame_ids for b in back.blocks] == [b.frame_ids for b in layout.blocks]
    probe = rng.uniform(-60, 60, (1000, 3))
    assert np.array_equal(back.assign_core(probe), layout.assign_core(probe))
    with pytest.raises(FileNotFoundError, match="not a blocks manifest"):
        read_blocks(tmp_path / "nowhere")


def _block_store(path, means, seed):
    from fpgs_flow.gaussians.store import GaussianStore

    n = len(means)
    rng = np.random.default_rng(seed)
    st = GaussianStore.create(path, n, sh_degree=1)
    st.write_rows(0, {
        "means": means.astype(np.float32),
        "log_scales": rng.normal(-2, 0.1, (n, 3)).astype(np.float32),
        "quats": np.tile([1, 0, 0, 0], (n, 1)).astype(np.float32),
        "opacity_logits": rng.normal(0, 1, n).astype(np.float32),
        "sh_dc": rng.normal(0, 1, (n, 3)).astype(np.float32),
        "sh_rest": np.zeros((n, 3, 3), np.float32),
        "block_id": np.zeros(n, np.int32),
        "instance_id": np.full(n, -1, np.int32),
    })
    return st


def test_merge_keeps_each_gaussian_once_in_its_core(tmp_path):
    from fpgs_flow.gaussians.store import GaussianStore

    rng = np.random.default_rng(3)
    c2w = street_cameras(rng, n=40)
    layout = partition_scene(c2w, [str(i) for i in range(40)], np.tile(INTR, (40, 1)), None, grid=(2, 2))
    stores, expected = {}, 0
    for b in layout.blocks:
        # each block's reconstruction spills over its core into the expanded region
        lo, hi = b.expanded_min, b.expanded_max
        means = np.column_stack([rng.uniform(lo, hi, (700, 2)), rng.uniform(0, 10, 700)])
        _block_store(tmp_path / b.block_id, means, b.index)
        stores[b.block_id] = tmp_path / b.block_id
        expected += int((layout.assign_core(means) == b.index).sum())
    stats = merge_block_stores(layout, stores, tmp_path / "merged")
    merged = GaussianStore.open(tmp_path / "merged")
    assert merged.n == expected == sum(s["kept"] for s in stats.values())
    data = merged.read(["means", "block_id"])
    assert np.array_equal(layout.assign_core(data["means"]), data["block_id"])
    assert len(np.unique(data["means"], axis=0)) == merged.n
    assert not (tmp_path / "merged.cropped").exists()
    with pytest.raises(ValueError, match="no reconstruction for block"):
        merge_block_stores(layout, {"b000": stores["b000"]}, tmp_path / "partial")


def write_frames(tmp_path, c2w):
    """A manifest folder whose frames.parquet holds these training cameras (128x96)."""
    mdir = tmp_path / "manifest"
    mdir.mkdir()
    n = len(c2w)
    pq.write_table(pa.table({
        "frame_id": [f"f{i}" for i in range(n)], "cam_to_world": [m.reshape(-1).tolist() for m in c2w],
        "fx": [100.0] * n, "fy": [100.0] * n, "cx": [64.0] * n, "cy": [48.0] * n,
        "width": [128] * n, "height": [96] * n, "split": ["train"] * n,
    }), mdir / "frames.parquet")
    return mdir


def test_partition_stage_writes_manifest_picture_and_publishes(tmp_path):
    from stages.partition import PartitionParams, partition

    rng = np.random.default_rng(4)
    c2w = street_cameras(rng, n=24)
    mdir, n = write_frames(tmp_path, c2w), len(c2w)
    pts = np.column_stack([rng.uniform(-40, 40, (400, 2)), rng.uniform(0, 10, 400)])
    pq.write_table(pa.table({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}), mdir / "points.parquet")
    out = tmp_path / "out"
    out.mkdir()
    ctx = StageContext(stage_name="partition", params=PartitionParams(grid=(2, 2)), inputs={"manifest": mdir},
                       out_dir=out, partition={})
    partition(ctx)
    import cv2

    img = cv2.imread(str(out / "blocks.png"))
    assert img is not None and img.shape == (800, 800, 3) and img.std() > 5
    assert ctx._published["block"] == ["b000", "b001", "b002", "b003"]
    assert json.loads((out / "blocks" / "blocks.json").read_text())["params"]["grid"] == [2, 2]
    assert sum(v["cameras"] for v in ctx._extra_meta["blocks"].values()) >= n


def test_partition_grid_from_a_target_of_cameras_or_points_per_block(tmp_path):
    from pydantic import ValidationError

    from fpgs_flow.engine import StageError
    from stages.partition import PartitionParams, grid_for, partition

    assert grid_for(400, 100) == (2, 2) and grid_for(600, 100) == (2, 3) and grid_for(10, 100) == (1, 1)
    rng = np.random.default_rng(5)
    c2w = street_cameras(rng, n=24)
    mdir, n = write_frames(tmp_path, c2w), len(c2w)
    pts = np.column_stack([rng.uniform(-40, 40, (900, 2)), rng.uniform(0, 10, 900)])

    def run(params, name):
        out = tmp_path / name
        out.mkdir()
        ctx = StageContext(stage_name="partition", params=params, inputs={"manifest": mdir}, out_dir=out, partition={})
        partition(ctx)
        return ctx, json.loads((out / "blocks" / "blocks.json").read_text())["params"]["grid"]

    with pytest.raises(StageError, match="points.parquet: points_per_block needs the manifest's points"):
        run(PartitionParams(points_per_block=100), "none")
    pq.write_table(pa.table({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}), mdir / "points.parquet")
    ctx, grid = run(PartitionParams(points_per_block=100, edges="point_quantiles"), "points")
    assert grid == [3, 3]  # 900 points / 100
    counts = [v["points"] for v in ctx._extra_meta["blocks"].values()]
    # point-quantile edges: every core holds about 100 points (each block also counts its margins)
    assert len(counts) == 9 and min(counts) >= 100 and max(counts) < 3 * 100
    _, grid = run(PartitionParams(cameras_per_block=12), "cameras")
    assert grid == [1, 2]
    with pytest.raises(ValidationError, match="not both"):
        PartitionParams(cameras_per_block=12, points_per_block=100)


def test_manifest_world_bounds_hold_the_expanded_region(tmp_path):
    from fpgs_flow.blocks.manifest import expanded_world_bounds

    rng = np.random.default_rng(5)
    c2w = street_cameras(rng, n=20)
    pts = np.column_stack([rng.uniform(-40, 40, (2000, 2)), rng.uniform(0, 10, 2000)])
    layout = partition_scene(c2w, [str(i) for i in range(20)], np.tile(INTR, (20, 1)), pts, grid=(2, 2))
    write_blocks(layout, tmp_path)
    rows = pq.read_table(tmp_path / "blocks.parquet").to_pylist()
    from fpgs_flow.blocks.partition import points_in_expanded

    for b, row in zip(layout.blocks, rows):
        lo, hi = np.asarray(row["bounds"][:3]), np.asarray(row["bounds"][3:])
        assert row["bounds"] == expanded_world_bounds(layout, b)
        inside = points_in_expanded(layout, b, pts)
        assert np.all((pts[inside] >= lo - 1e-9) & (pts[inside] <= hi + 1e-9))


def test_foreign_pixels_are_those_whose_nearest_point_is_outside_the_block():
    """A block's own wall in front hides the foreign wall behind it; the rest
    of the foreign wall is masked; pixels no point covers stay in the loss."""
    from fpgs_flow.blocks.ownership import foreign_pixel_mask, point_spacing
    from fpgs_flow.gaussians.camera import Camera

    cam = Camera(64, 48, 40.0, 40.0, 32.0, 24.0)  # at the origin, looking down +Z
    own_wall = np.array([[x, y, 5.0] for x in np.linspace(-2, 0, 81) for y in np.linspace(-2, 2, 161)])
    # the foreign wall behind spans the upper half of the image only (OpenCV y down)
    far_wall = np.array([[x, y, 10.0] for x in np.linspace(-6, 6, 121) for y in np.linspace(-3, 0, 31)])
    xyz = np.concatenate([own_wall, far_wall])
    own = np.arange(len(xyz)) < len(own_wall)
    foreign = foreign_pixel_mask(cam, xyz, own, point_spacing(xyz))
    assert foreign.shape == (48, 64)
    # upper left: own wall in front of the foreign one
    assert not foreign[13:22, 18:30].any()
    # upper right: only the foreign wall
    assert foreign[13:22, 36:54].all()
    # lower right: no points at all
    assert not foreign[28:46, 36:60].any()


def test_masked_photometric_loss_ignores_masked_pixels():
    import torch

    from fpgs_flow.recon.losses import photometric_loss

    target = torch.rand(20, 30, 3, generator=torch.Generator().manual_seed(0))
    render = target.clone()
    render[:, 15:] = 1.0 - render[:, 15:]  # wrong on the right half
    mask = torch.zeros(20, 30)
    mask[:, :10] = 1.0
    assert float(photometric_loss(render, target, 0.0, mask=mask)) == pytest.approx(0.0, abs=1e-7)
    assert float(photometric_loss(render, target, 0.2)) > 0.1
    full = torch.ones(20, 30)
    assert float(photometric_loss(render, target, 0.2, mask=full)) == pytest.approx(
        float(photometric_loss(render, target, 0.2)), rel=1e-5)
