"""Bad input gives one clear error naming the file (and line); nothing
already ingested is lost; a re-run only re-reads what changed."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from fpgs_flow.data.ingest import ingest
from fpgs_flow.data.manifest import load_manifest
from fpgs_flow.samples.city import generate_city
from fpgs_flow.samples.drive import SEQUENCE, generate_drive


@pytest.fixture(scope="module")
def city_txt(tmp_path_factory):
    return generate_city(tmp_path_factory.mktemp("c") / "ds", "tiny", seed=0, model_format="txt", styles=()).root


@pytest.fixture(scope="module")
def drive_src(tmp_path_factory):
    return generate_drive(tmp_path_factory.mktemp("d") / "ds", "tiny", seed=0).root


@pytest.fixture
def city(city_txt, tmp_path):
    root = tmp_path / "city"
    shutil.copytree(city_txt, root)
    return root


@pytest.fixture
def drive(drive_src, tmp_path):
    root = tmp_path / "drive"
    shutil.copytree(drive_src, root)
    return root


def _edit_image_line(root, image_id, fn):
    f = root / "sparse/0/images.txt"
    lines = f.read_text().splitlines()
    for n, line in enumerate(lines):
        if line and not line.startswith("#") and line.split()[0] == str(image_id):
            parts = line.split()
            lines[n] = " ".join(fn(parts))
            break
    f.write_text("\n".join(lines) + "\n")
    return n + 1


def test_missing_image(city, tmp_path):
    (city / "images/view_0003.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"view_0003\.png: image not found"):
        ingest("colmap", city, tmp_path / "m")


def test_unreadable_image(city, tmp_path):
    (city / "images/view_0005.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"view_0005\.png: image is unreadable"):
        ingest("colmap", city, tmp_path / "m")


def test_mismatched_image_size(city, tmp_path):
    cv2.imwrite(str(city / "images/view_0002.png"), np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(ValueError, match=r"view_0002\.png: image is 12x10 but .*cameras\.txt camera 1 says 80x60"):
        ingest("colmap", city, tmp_path / "m")


def test_nan_pose_names_file_and_line(city, tmp_path):
    line = _edit_image_line(city, 4, lambda p: p[:1] + ["nan"] + p[2:])
    with pytest.raises(ValueError, match=rf"images\.txt line {line}: pose contains NaN"):
        ingest("colmap", city, tmp_path / "m")


def test_non_rigid_kitti_pose_names_line(drive, tmp_path):
    f = drive / "data_poses" / SEQUENCE / "poses.txt"
    lines = f.read_text().splitlines()
    vals = lines[2].split()
    vals[1] = str(float(vals[1]) * 1.5)  # scale the first rotation entry
    lines[2] = " ".join(vals)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"poses\.txt line 3 \(frame \d+\): pose rotation is not orthonormal"):
        ingest("kitti360", drive, tmp_path / "m", sequence=SEQUENCE)


def test_frames_without_poses_are_skipped_and_counted(city, drive, tmp_path):
    shutil.copy(city / "images/view_0001.png", city / "images/extra_unposed.png")
    m = ingest("colmap", city, tmp_path / "c")
    assert m.n_frames == 16 and m.info["skipped"]["no_pose"] == 1
    f = drive / "data_poses" / SEQUENCE / "poses.txt"
    lines = f.read_text().splitlines()
    f.write_text("\n".join(lines[:2] + lines[3:]) + "\n")  # drop one pose
    m = ingest("kitti360", drive, tmp_path / "d", sequence=SEQUENCE)
    assert m.info["skipped"]["no_pose"] == 2 + 1  # 2 leading unposed + the dropped one


def test_unknown_camera_model(city, tmp_path):
    f = city / "sparse/0/cameras.txt"
    lines = [ln for ln in f.read_text().splitlines() if ln.startswith("#")]
    f.write_text("\n".join(lines + ["1 OPENCV_FISHEYE 80 60 57.1 57.1 40 30 0.01 0 0 0"]) + "\n")
    with pytest.raises(ValueError, match=r"cameras\.txt camera 1: camera model OPENCV_FISHEYE is not supported"):
        ingest("colmap", city, tmp_path / "m")
    f.write_text("\n".join(lines + ["1 NO_SUCH_MODEL 80 60 57.1 57.1 40 30"]) + "\n")
    with pytest.raises(ValueError, match=r"sparse/0: cannot read COLMAP model"):
        ingest("colmap", city, tmp_path / "m")


def test_malformed_xml_names_line(drive, tmp_path):
    xml = drive / "data_3d_bboxes" / "train_full" / f"{SEQUENCE}.xml"
    lines = xml.read_text().splitlines()
    lines[5] = lines[5].replace("</cols>", "</colz>")
    xml.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"\.xml line 6 column \d+: malformed XML"):
        ingest("kitti360", drive, tmp_path / "m", sequence=SEQUENCE)


def test_missing_calibration_and_root(drive, tmp_path):
    (drive / "calibration" / "perspective.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"perspective\.txt: calibration file not found"):
        ingest("kitti360", drive, tmp_path / "m", sequence=SEQUENCE)
    with pytest.raises(FileNotFoundError, match="dataset root not found"):
        ingest("colmap", tmp_path / "nope", tmp_path / "m")


def test_failed_rerun_keeps_manifest_and_fixed_rerun_reads_only_changes(city, tmp_path):
    out = tmp_path / "m"
    first = ingest("colmap", city, out)
    assert first.info["images_decoded"] == 16
    good = (city / "images/view_0006.png").read_bytes()
    (city / "images/view_0006.png").write_bytes(b"broken")
    with pytest.raises(ValueError, match="view_0006"):
        ingest("colmap", city, out)
    kept = load_manifest(out)  # the earlier manifest is intact
    assert kept.frames.equals(first.frames)
    (city / "images/view_0006.png").write_bytes(good)
    again = ingest("colmap", city, out)
    assert again.info["images_decoded"] == 1 and again.info["images_reused"] == 15
    assert again.frames.equals(first.frames)
