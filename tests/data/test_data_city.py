"""Synthetic city -> COLMAP files -> manifest round trip, tracks, styles."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from fpgs_flow.data import labels as L
from fpgs_flow.data.ingest import ingest
from fpgs_flow.data.manifest import load_manifest
from fpgs_flow.samples.city import SIZES, TEST_EVERY, generate_city


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    root = tmp_path_factory.mktemp("city")
    return generate_city(root / "ds", "tiny", seed=0)


@pytest.mark.parametrize("model_format", ["bin", "txt"])
def test_round_trip_reproduces_true_cameras(city, tmp_path, model_format):
    if model_format == "bin":
        res = city
    else:  # same world written as a text model
        res = generate_city(tmp_path / "txt", "tiny", seed=0, model_format="txt", styles=())
        assert (res.root / "sparse/0/images.txt").is_file()
    m = ingest("colmap", res.root, tmp_path / "manifest")
    assert m.n_frames == len(res.cameras)
    c2w = m.cam_to_world()
    k = m.intrinsics()
    rows = m.frame_rows()
    for i, cam in enumerate(res.cameras):
        assert rows[i]["frame_id"] == cam.name
        assert (rows[i]["width"], rows[i]["height"]) == (cam.width, cam.height)
        np.testing.assert_allclose(k[i], [cam.fx, cam.fy, cam.cx, cam.cy], atol=1e-6, rtol=0)
        np.testing.assert_allclose(c2w[i], cam.cam_to_world, atol=1e-6, rtol=0)
        assert rows[i]["camera_model"] == "PINHOLE" and rows[i]["distortion"] == []
    splits = [r["split"] for r in rows]
    assert [r["frame_id"] for r in rows if r["split"] == "test"] == res.test_names
    assert splits.count("test") == len(res.cameras[::TEST_EVERY])


def test_manifest_points_semantics_depth(city, tmp_path):
    m = ingest("colmap", city.root, tmp_path / "m")
    assert m.points is not None and m.points.num_rows == len(city.points_xyz)
    xyz, rgb = m.points_xyz_rgb()
    np.testing.assert_allclose(xyz, city.points_xyz, atol=1e-9)
    for row in m.frame_rows():
        assert (m.root / row["semantic_path"]).is_file()
        assert (m.root / row["depth_path"]).is_file()
    # reload from disk gives the same table
    again = load_manifest(tmp_path / "m")
    assert again.frames.equals(m.frames)
    assert again.info["schema_version"] == 1 and again.info["reader"] == "colmap"


def test_tracks_are_real_observations(city):
    rec = pycolmap.Reconstruction(str(city.root / "sparse/0"))
    assert rec.num_points3D() == len(city.points_xyz) > 500
    cams = {i + 1: c for i, c in enumerate(city.cameras)}
    checked = 0
    for pid, pt in list(rec.points3D.items())[:300]:
        assert pt.track.length() >= 2
        for el in pt.track.elements:
            cam = cams[el.image_id]
            obs = rec.images[el.image_id].points2D[el.point2D_idx]
            assert obs.point3D_id == pid
            pc = cam.world_to_cam[:3, :3] @ pt.xyz + cam.world_to_cam[:3, 3]
            uv = np.array([cam.fx * pc[0] / pc[2] + cam.cx, cam.fy * pc[1] / pc[2] + cam.cy])
            np.testing.assert_allclose(obs.xy, uv, atol=1e-6)
            # the point is the visible surface there: depth map agrees
            dep = np.load(city.root / f"depths/{cam.name[:-4]}.npy")
            assert abs(dep[int(uv[1]), int(uv[0])] - pc[2]) < 0.02 * pc[2] + 0.05
            checked += 1
    assert checked > 600


def test_labels_depth_and_images_are_consistent(city):
    import cv2

    seen = set()
    for cam in city.cameras:
        stem = cam.name[:-4]
        img = cv2.imread(str(city.root / "images" / cam.name))
        lab = cv2.imread(str(city.root / "semantics" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        dep = np.load(city.root / "depths" / f"{stem}.npy")
        assert img.shape == (cam.height, cam.width, 3) and lab.shape == (cam.height, cam.width)
        assert lab.dtype == np.uint8 and dep.dtype == np.float32
        np.testing.assert_array_equal(dep == 0, lab == L.SKY)
        seen |= set(np.unique(lab).tolist())
    assert {L.ROAD, L.SIDEWALK, L.BUILDING, L.VEGETATION, L.SKY, L.CAR} <= seen
    assert seen <= set(L.BY_ID)


def test_styles_and_scene_json(city):
    import cv2

    scene = json.loads((city.root / "scene.json").read_text())
    assert scene["test_images"] == city.test_names and scene["kind"] == "city"
    day = {n: cv2.imread(str(city.root / "images" / n)) for n in city.test_names}
    for style in ("sunset", "winter", "night"):
        files = city.styles[style]
        assert len(files["references"]) == SIZES["tiny"].n_references
        for ref, sem in zip(files["references"], files["reference_semantics"]):
            assert (city.root / ref).is_file() and (city.root / sem).is_file()
        for rel, name in zip(files["test_views"], city.test_names):
            styled = cv2.imread(str(city.root / rel))
            assert styled.shape == day[name].shape
            # a palette swap really changes the colours
            assert np.abs(styled.astype(float) - day[name]).mean() > 10


def test_generation_is_deterministic_and_seeded(city, tmp_path):
    again = generate_city(tmp_path / "a", "tiny", seed=0, styles=())
    other = generate_city(tmp_path / "b", "tiny", seed=1, styles=())
    for name in ("view_0003.png", "view_0011.png"):
        assert (city.root / "images" / name).read_bytes() == (again.root / "images" / name).read_bytes()
    assert (city.root / "sparse/0/points3D.bin").read_bytes() == (again.root / "sparse/0/points3D.bin").read_bytes()
    a = np.stack([c.cam_to_world for c in city.cameras])
    b = np.stack([c.cam_to_world for c in other.cameras])
    assert np.abs(a - b).max() > 1e-3 or (city.root / "images/view_0003.png").read_bytes() != (other.root / "images/view_0003.png").read_bytes()


def test_unknown_size_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown city size 'huge'"):
        generate_city(tmp_path, "huge")
