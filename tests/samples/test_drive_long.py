"""The long synthetic drive's curved route (sizes long / long_tiny): turns,
poses spaced along the route, cars entering and leaving view, the KITTI-360
reader and the 4D box code on it; the straight sizes keep their street."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fpgs_flow.data import labels as L
from fpgs_flow.data.ingest import ingest
from fpgs_flow.samples.drive import LANE, SEQUENCE, SIZES, generate_drive
from fpgs_flow.samples.drive_route import EGO_LANE, ROUTES, Route, ego_arc_lengths, route_cars


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return generate_drive(tmp_path_factory.mktemp("long") / "ds", "long_tiny", seed=0, styles=("sunset",))


@pytest.fixture(scope="module")
def manifest(drive, tmp_path_factory):
    return ingest("kitti360", drive.root, tmp_path_factory.mktemp("m") / "manifest", sequence=SEQUENCE)


_UNIT = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def _headings(c2w: np.ndarray) -> np.ndarray:
    fwd = c2w[:, :3, 2]  # the camera's viewing direction
    return np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))


def _cam00(manifest) -> list[dict]:
    return sorted((r for r in manifest.frame_rows() if r["camera"] == "00"), key=lambda r: r["frame_index"])


def test_route_turns_and_is_not_a_line(manifest):
    c2w = np.stack([np.reshape(r["cam_to_world"], (4, 4)) for r in _cam00(manifest)])
    h = _headings(c2w)
    assert np.degrees(np.abs(np.diff(h)).sum()) > 60.0
    assert np.degrees(h.max() - h.min()) > 60.0  # a left turn, then a right one
    xy = c2w[:, :2, 3]
    chord = (xy[-1] - xy[0]) / np.linalg.norm(xy[-1] - xy[0])
    rel = xy - xy[0]
    off = np.abs(chord[0] * rel[:, 1] - chord[1] * rel[:, 0])
    assert off.max() > 5.0  # the trajectory leaves the line through its ends


def test_poses_spaced_along_a_route_of_the_expected_length(drive, manifest):
    spec, route = SIZES["long_tiny"], Route(ROUTES["long_tiny"])
    s = ego_arc_lengths(route, spec.speed, spec.unposed + spec.n_frames)[spec.unposed:]
    xy = np.stack([np.reshape(r["cam_to_world"], (4, 4))[:2, 3] for r in _cam00(manifest)])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    # the ego slows into the turns (in the inner lane of a right turn, to half the centreline's pace)
    assert step.min() > 0.4 * ROUTES["long_tiny"].turn_speed and step.max() < 1.25 * spec.speed
    assert step.sum() == pytest.approx(s[-1] - s[0], rel=0.05)
    # both corners are passed, and every IMU position is in the ego lane of the route
    arcs = route.arcs()
    assert s[0] < arcs[0, 0] and s[-1] > arcs[-1, 1]
    imu = drive.imu_poses[:, :2, 3]
    centre, _ = route.at(s)
    assert np.allclose(np.linalg.norm(imu - centre, axis=1), abs(EGO_LANE), atol=0.25)
    facts = json.loads((drive.root / "drive.json").read_text())["route"]
    assert facts["corners_deg"] == [90, -90] and facts["ego_distance_m"] == pytest.approx(step.sum(), rel=0.02)


def test_cars_enter_and_leave_view(drive):
    facts = json.loads((drive.root / "drive.json").read_text())
    moving = facts["moving_instances"]
    inst_dir = drive.root / "data_2d_semantics" / "train" / SEQUENCE / "image_00" / "instance"
    counts = np.array([[int((np.asarray(Image.open(inst_dir / f"{f:010d}.png")) == m).sum()) for m in moving]
                       for f in drive.frames])  # (frames, cars) pixels
    seen = counts > 10
    entering = [k for k in range(len(moving)) if not seen[0, k] and seen[:, k].any()]
    leaving = [k for k in range(len(moving)) if seen[:, k].any() and not seen[-1, k]]
    assert len(entering) >= 2 and len(leaving) >= 2
    assert any(k in leaving for k in entering)  # one comes and goes within the drive
    assert facts["route"]["cars"]["overtaking"] >= 1 and facts["route"]["cars"]["oncoming"] >= 1


def test_ingest_reads_every_frame_pose_and_box(drive, manifest):
    rows = manifest.frame_rows()
    assert len(rows) == 2 * len(drive.frames) and manifest.info["skipped"]["no_pose"] == len(drive.unposed_frames)
    by = {(r["camera"], r["frame_index"]): r for r in rows}
    for cam, cams in drive.cameras.items():
        assert sorted(f for c, f in by if c == cam) == drive.frames
        for tc in cams:
            np.testing.assert_allclose(np.reshape(by[(cam, tc.frame_index)]["cam_to_world"], (4, 4)), tc.cam_to_world, atol=1e-9)
    obj = manifest.objects.to_pylist()
    moving = {r["instance_id"] for r in obj if r["frame_index"] >= 0}
    assert len(moving) == SIZES["long_tiny"].n_moving
    for inst in moving:
        assert sorted(r["frame_index"] for r in obj if r["instance_id"] == inst) == drive.frames
    assert sum(r["frame_index"] == -1 for r in obj) > 0  # the parked cars


def test_devkit_reads_the_curved_drive(drive):
    project = pytest.importorskip("kitti360scripts.helpers.project")
    for cam_id, cams in ((0, drive.cameras["00"]), (1, drive.cameras["01"])):
        dk = project.CameraPerspective(str(drive.root), SEQUENCE, cam_id)
        for tc in cams:
            np.testing.assert_allclose(dk.cam2world[tc.frame_index], tc.cam_to_world, atol=1e-9)


def test_boxes_put_the_cars_on_the_road_where_the_images_show_them(drive, manifest):
    """The 4D code's box tracks project onto the cars' pixels, and the seen
    cars stand on road: the label map just below them says road."""
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.metrics import box_mask
    from fpgs_flow.dynamic.render import camera_at

    tracks = BoxTracks.from_objects(manifest.objects, SEQUENCE, manifest.frames)
    rows = manifest.frame_rows()
    sem_dir = drive.root / "data_2d_semantics" / "train" / SEQUENCE / "image_00"
    checked, below = 0, []
    for f in drive.frames[::3]:
        inst = np.asarray(Image.open(sem_dir / "instance" / f"{f:010d}.png")).astype(np.int64)
        sem = np.asarray(Image.open(sem_dir / "semantic" / f"{f:010d}.png"))
        cam = camera_at(rows, f, "00")
        for iid, m in tracks.transforms_at(float(f)).items():
            pix = inst == iid  # label * 1000 + instance, as in the instance maps
            if pix.sum() < 20:
                continue
            # a car alongside has corners behind the camera: its box is cut at the near plane, not shrunk
            assert (box_mask(cam, {iid: m})[pix]).mean() > 0.9
            cols = np.flatnonzero(pix.any(axis=0))
            low = pix.shape[0] - 1 - np.argmax(pix[::-1, cols], axis=0)  # lowest car pixel per column
            ok = low + 2 < pix.shape[0]
            below += list(sem[low[ok] + 2, cols[ok]])
            checked += 1
    assert checked >= 10
    assert np.mean(np.asarray(below) == L.ROAD) > 0.7


def test_long_size_meets_its_brief():
    """The long drive's plan, without rendering it: frames, distance, turns
    passed, resolution, and cars that overtake or come towards the ego."""
    spec, route = SIZES["long"], Route(ROUTES["long"])
    n = spec.unposed + spec.n_frames
    s = ego_arc_lengths(route, spec.speed, n)
    assert spec.n_frames >= 1000 and (spec.width, spec.height) >= (704, 188)
    assert s[-1] - s[spec.unposed] > 1000.0
    assert sum(s[spec.unposed] < a and s[-1] > b for a, b in route.arcs()) >= 2
    cars = route_cars(route, spec.speed, 0, s, 1)
    assert len(cars) == spec.n_moving >= 30
    ego, _ = route.at(s, EGO_LANE)
    for kind, before, after in (("overtaking", -1, 1), ("oncoming", 1, -1)):
        passing = 0
        for c in (c for c in cars if c["kind"] == kind):
            _, h = route.at(s)
            ahead = np.sign(np.einsum("ij,ij->i", np.stack([c["x"], c["y"]], 1) - ego, np.stack([np.cos(h), np.sin(h)], 1)))
            passing += bool(ahead[0] == before and ahead[-1] == after)
        assert passing >= 5, kind


def test_straight_sizes_keep_their_straight_street(tiny_drive):
    """Structure of the straight drive (tiny, generated as small and medium
    are): the ego stays in its lane along +X at constant speed, two moving
    cars, no route in drive.json."""
    facts = json.loads((tiny_drive / "drive.json").read_text())
    assert "route" not in facts and len(facts["moving_instances"]) == SIZES["tiny"].n_moving
    poses = np.loadtxt(tiny_drive / "data_poses" / SEQUENCE / "poses.txt")
    xyz = poses[:, 1:].reshape(-1, 3, 4)[:, :, 3]
    assert np.allclose(np.diff(xyz[:, 0]), SIZES["tiny"].speed) and np.allclose(xyz[:, 2], 0.9)
    assert np.all(np.abs(xyz[:, 1] + LANE) <= 0.25 + 1e-9)
    assert [int(f) for f in poses[:, 0]] == facts["frames"]
    assert all(not s.route for k, s in SIZES.items() if not k.startswith("long"))


def test_manifests_take_the_long_sizes():
    from fpgs_flow.data.dataset_spec import SyntheticSpec, load_dataset_spec
    from fpgs_flow.samples.recipe import dataset_recipe

    with pytest.raises(ValueError, match="city has no size long"):
        SyntheticSpec(kind="city", size="long")
    spec = load_dataset_spec(Path(__file__).resolve().parents[2] / "data_manifests" / "sample_drive_long.yaml")
    long = SIZES["long"]
    assert spec["frames"] == f"{long.unposed}:{long.unposed + long.n_frames - 1}" and spec["test_every"] == 8
    assert spec["cameras"] == ["00", "01"] and Path(spec["root"]).name == "sample_drive_long"
    if not Path(spec["root"]).is_dir():  # not generated yet: the recipe's synth stage makes it
        _, recipe = dataset_recipe(spec)
        assert recipe["stages"][0]["params"] == {"kind": "drive", "size": "long", "seed": 0}


def test_timestamps_run_past_a_minute(tmp_path):
    """A drive of 1,004 frames at 10 Hz runs 100 s: its timestamps.txt carries
    the minutes and the reader gets 0.1 s steps throughout."""
    from fpgs_flow.data.kitti360_files import read_timestamps
    from fpgs_flow.samples.drive import capture_timestamp

    n = SIZES["long"].unposed + SIZES["long"].n_frames
    path = tmp_path / "timestamps.txt"
    path.write_text("".join(capture_timestamp(f) + "\n" for f in range(n)))
    t = np.asarray(read_timestamps(path))
    assert len(t) == n and np.allclose(np.diff(t), 0.1)
