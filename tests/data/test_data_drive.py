"""Synthetic drive in the KITTI-360 layout against the official devkit."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from fpgs_flow.data import labels as L
from fpgs_flow.data.ingest import ingest, ingest_sequences
from fpgs_flow.data.kitti360 import read_bboxes
from fpgs_flow.samples.drive import SEQUENCE, generate_drive


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return generate_drive(tmp_path_factory.mktemp("drive") / "ds", "tiny", seed=0)


@pytest.fixture(scope="module")
def manifest(drive, tmp_path_factory):
    return ingest("kitti360", drive.root, tmp_path_factory.mktemp("m") / "manifest", sequence=SEQUENCE)


def test_reader_agrees_with_official_devkit_every_frame(drive, manifest):
    project = pytest.importorskip("kitti360scripts.helpers.project")
    rows = manifest.frame_rows()
    assert len(rows) == 2 * len(drive.frames)
    for cam_id in (0, 1):
        dk = project.CameraPerspective(str(drive.root), SEQUENCE, cam_id)
        mine = [r for r in rows if r["camera"] == f"{cam_id:02d}"]
        assert [r["frame_index"] for r in mine] == drive.frames
        assert sorted(int(f) for f in dk.cam2world) == drive.frames
        for r in mine:
            np.testing.assert_allclose([r["fx"], r["fy"], r["cx"], r["cy"]], [dk.K[0, 0], dk.K[1, 1], dk.K[0, 2], dk.K[1, 2]], atol=1e-12)
            assert (r["width"], r["height"]) == (dk.width, dk.height)
            np.testing.assert_allclose(np.reshape(r["cam_to_world"], (4, 4)), dk.cam2world[r["frame_index"]], atol=1e-9)


def test_reader_reproduces_generator_cameras(drive, manifest):
    rows = {(r["camera"], r["frame_index"]): r for r in manifest.frame_rows()}
    for cam, lst in drive.cameras.items():
        for tc in lst:
            r = rows[(cam, tc.frame_index)]
            np.testing.assert_allclose(np.reshape(r["cam_to_world"], (4, 4)), tc.cam_to_world, atol=1e-9)
            np.testing.assert_allclose([r["fx"], r["fy"], r["cx"], r["cy"]], [tc.fx, tc.fy, tc.cx, tc.cy], atol=1e-9)
    # stereo: camera 01 sits 0.6 m to the right of camera 00, same orientation
    a, b = rows[("00", drive.frames[0])], rows[("01", drive.frames[0])]
    ma, mb = np.reshape(a["cam_to_world"], (4, 4)), np.reshape(b["cam_to_world"], (4, 4))
    np.testing.assert_allclose(ma[:3, :3], mb[:3, :3], atol=1e-9)
    np.testing.assert_allclose(ma[:3, :3].T @ (mb[:3, 3] - ma[:3, 3]), [0.6, 0, 0], atol=1e-9)


def test_unposed_frames_skipped_and_counted(drive, manifest):
    assert drive.unposed_frames and manifest.info["skipped"]["no_pose"] == len(drive.unposed_frames)


def test_moving_cars_have_one_box_per_frame(drive, manifest):
    obj = manifest.objects.to_pylist()
    dynamic = [o for o in obj if o["dynamic"]]
    ids = {o["instance_id"] for o in dynamic}
    assert len(ids) >= 2
    for inst in ids:
        frames = sorted(o["frame_index"] for o in dynamic if o["instance_id"] == inst)
        assert frames == drive.frames
        assert all(o["semantic_id"] == L.CAR and o["label"] == "car" for o in dynamic if o["instance_id"] == inst)
    # the per-frame transform moves and carries the box scale
    inst = sorted(ids)[0]
    m = [np.reshape(o["obj_to_world"], (4, 4)) for o in sorted(dynamic, key=lambda o: o["frame_index"]) if o["instance_id"] == inst]
    assert np.linalg.norm(m[-1][:3, 3] - m[0][:3, 3]) > 1.0
    np.testing.assert_allclose(np.linalg.norm(m[0][:3, :3], axis=0), [4.2, 1.8, 1.5], atol=1e-9)
    static = [o for o in obj if not o["dynamic"]]
    assert static and all(o["frame_index"] == -1 for o in static)


def test_semantics_instances_and_points(drive, manifest):
    import cv2

    moving = set()
    for r in manifest.frame_rows():
        sem = cv2.imread(str(drive.root / r["semantic_path"]), cv2.IMREAD_UNCHANGED)
        inst = cv2.imread(str(drive.root / r["semantic_path"].replace("/semantic/", "/instance/")), cv2.IMREAD_UNCHANGED)
        assert sem.shape == (r["height"], r["width"]) and inst.dtype == np.uint16
        np.testing.assert_array_equal(inst // 1000, sem)
        moving |= set(np.unique(inst[sem == L.CAR]).tolist())
    dyn = {o["instance_id"] for o in manifest.objects.to_pylist() if o["dynamic"]}
    assert dyn & moving, "moving cars must be visible in the label maps"
    assert manifest.points is not None and manifest.points.num_rows > 100


def test_dynamic_lidar_map(drive, manifest, tmp_path):
    """dynamic/*.ply -> dynamic_points.parquet: moving-car points only, from
    training frames only, each inside its instance's box at its timestamp."""
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.scene import load_dynamic_points, points_in_box

    d = load_dynamic_points(manifest.path, SEQUENCE)
    assert d is not None and len(d.xyz) > 100
    moving = {o["instance_id"] for o in manifest.objects.to_pylist() if o["dynamic"]}
    assert set(np.unique(d.instance_ids).tolist()) == moving
    assert not set(np.unique(d.timestamps).tolist()) & set(drive.test_frames)
    tracks = BoxTracks.from_objects(manifest.objects, SEQUENCE, manifest.frames)
    for inst in moving:
        for ts in np.unique(d.timestamps[d.instance_ids == inst]):
            sel = (d.instance_ids == inst) & (d.timestamps == ts)
            inside, _ = points_in_box(d.xyz[sel], tracks.tracks[inst].box_at(float(ts)), margin=0.02)
            assert inside.mean() > 0.99
    # a dynamic map without timestamps is refused, naming the file
    bad = tmp_path / "ds"
    shutil.copytree(drive.root, bad)
    from plyfile import PlyData, PlyElement

    f = next((bad / "data_3d_semantics" / "train" / SEQUENCE / "dynamic").glob("*.ply"))
    v = PlyData.read(str(f))["vertex"].data
    stripped = np.empty(len(v), dtype=[(n, v.dtype[n]) for n in v.dtype.names if n != "timestamp"])
    for n in stripped.dtype.names:
        stripped[n] = v[n]
    PlyData([PlyElement.describe(stripped, "vertex")]).write(str(f))
    with pytest.raises(ValueError, match=rf"{f.name}: PLY vertex lacks timestamp"):
        ingest("kitti360", bad, tmp_path / "m2", sequence=SEQUENCE)


def test_frame_range_cameras_and_timestamps(drive, tmp_path):
    lo, hi = drive.frames[1], drive.frames[3]
    m = ingest("kitti360", drive.root, tmp_path / "m", sequence=SEQUENCE, frames=f"{lo}:{hi}", cameras=("01",))
    rows = m.frame_rows()
    assert [r["frame_index"] for r in rows] == [lo, lo + 1, lo + 2]
    assert {r["camera"] for r in rows} == {"01"}
    ts = [r["timestamp"] for r in rows]
    np.testing.assert_allclose(np.diff(ts), 0.1, atol=1e-9)
    assert all(lo <= o["frame_index"] <= hi for o in m.objects.to_pylist() if o["dynamic"])


def test_cam0_to_world_fallback_matches_poses(drive, tmp_path, manifest):
    root = tmp_path / "copy"
    shutil.copytree(drive.root, root)
    (root / "data_poses" / SEQUENCE / "poses.txt").unlink()
    m = ingest_sequences(root, [SEQUENCE], tmp_path / "m")
    assert m.info["pose_source"] == "cam0_to_world.txt"
    np.testing.assert_allclose(m.cam_to_world(), manifest.cam_to_world(), atol=1e-9)


def test_bbox_xml_parsing(drive):
    rows = read_bboxes(drive.root / "data_3d_bboxes" / "train" / f"{SEQUENCE}.xml", SEQUENCE)
    assert len(rows) == len(drive.boxes)
    for row, box in zip(rows, drive.boxes):
        np.testing.assert_allclose(np.reshape(row["obj_to_world"], (4, 4)), box["transform"], atol=1e-12)


def test_style_references_and_test_view_ground_truth(drive, manifest):
    import cv2

    test_rows = [r for r in manifest.frame_rows() if r["split"] == "test"]
    assert sorted({r["frame_index"] for r in test_rows}) == drive.test_frames
    for style in ("sunset", "winter", "night"):
        files = drive.styles[style]
        assert files["references"] and len(files["references"]) == len(files["reference_semantics"])
        for r in test_rows:
            rel = f"styles/{style}/test_views/image_{r['camera']}/{r['frame_index']:010d}.png"
            assert rel in files["test_views"]
            styled = cv2.imread(str(drive.root / rel))
            day = cv2.imread(str(drive.root / r["image_path"]))
            assert styled.shape == day.shape and np.abs(styled.astype(float) - day).mean() > 5
