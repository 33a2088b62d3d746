"""COLMAP camera models and undistortion; nerfstudio axes conversion."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest

from fpgs_flow.data.colmap import camera_params
from fpgs_flow.data.ingest import detect_reader, ingest
from fpgs_flow.samples.city import generate_city

MODELS = {
    "PINHOLE": ([50.0, 52.0, 31.5, 23.5], (50.0, 52.0, 31.5, 23.5, [])),
    "SIMPLE_PINHOLE": ([50.0, 31.5, 23.5], (50.0, 50.0, 31.5, 23.5, [])),
    "SIMPLE_RADIAL": ([50.0, 31.5, 23.5, -0.1], (50.0, 50.0, 31.5, 23.5, [-0.1, 0.0, 0.0, 0.0])),
    "RADIAL": ([50.0, 31.5, 23.5, -0.1, 0.02], (50.0, 50.0, 31.5, 23.5, [-0.1, 0.02, 0.0, 0.0])),
    "OPENCV": ([50.0, 52.0, 31.5, 23.5, -0.1, 0.02, 0.001, -0.002], (50.0, 52.0, 31.5, 23.5, [-0.1, 0.02, 0.001, -0.002])),
}


def _model_dataset(root, model, params, fmt="bin"):
    """Two posed images of one camera of the given model."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=64, height=48, params=params, camera_id=1))
    (root / "images").mkdir(parents=True)
    (root / "semantics").mkdir()
    rng = np.random.default_rng(0)
    for i in (1, 2):
        img = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"im{i}.png"), img)
        lab = np.zeros((48, 64), np.uint8)
        lab[:, 32:] = 7  # left half unlabeled, right half road
        cv2.imwrite(str(root / "semantics" / f"im{i}.png"), lab)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0.0, 0.0, 1.0])), np.array([0.5 * i, 0.0, 0.0]))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"im{i}.png", camera_id=1, image_id=i), pose)
    (root / "sparse" / "0").mkdir(parents=True)
    getattr(rec, f"write_{'binary' if fmt == 'bin' else 'text'}")(str(root / "sparse" / "0"))
    return root


@pytest.mark.parametrize("model", list(MODELS))
def test_camera_models_carried(tmp_path, model):
    params, want = MODELS[model]
    root = _model_dataset(tmp_path / "ds", model, params, fmt="txt" if model == "RADIAL" else "bin")
    m = ingest("colmap", root, tmp_path / "m", undistort="carry")
    r = m.frame_rows()[0]
    np.testing.assert_allclose([r["fx"], r["fy"], r["cx"], r["cy"]], want[:4])
    np.testing.assert_allclose(r["distortion"], want[4])
    assert r["camera_model"] == ("OPENCV" if want[4] else "PINHOLE")
    assert m.info["undistorted"] is False
    np.testing.assert_allclose(np.reshape(r["cam_to_world"], (4, 4))[:3, 3], [-0.5, 0.0, 0.0])


def test_opencv_undistortion_into_cache(tmp_path):
    params, _ = MODELS["OPENCV"]
    root = _model_dataset(tmp_path / "ds", "OPENCV", params)
    cache = tmp_path / "cache"
    m = ingest("colmap", root, tmp_path / "m", undistort="opencv", cache_dir=cache)
    assert m.info["undistorted"] is True and m.root == cache.resolve()
    # recorded relative to the manifest folder (portable), resolved to the dataset
    assert (m.path / m.info["source_root"]).resolve() == root.resolve()
    r = m.frame_rows()[0]
    assert r["camera_model"] == "PINHOLE" and r["distortion"] == []
    img = cv2.imread(str(m.root / r["image_path"]))
    assert img.shape == (48, 64, 3)
    lab = cv2.imread(str(m.root / r["semantic_path"]), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(lab)) <= {0, 7}  # nearest-neighbour keeps label ids
    # the new intrinsics map an undistorted pixel to the original distorted one
    k = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1]])
    new_k = np.array([[r["fx"], 0, r["cx"]], [0, r["fy"], r["cy"]], [0, 0, 1]])
    pt = np.array([[[40.0, 30.0]]])
    ray = cv2.undistortPoints(pt, new_k, None)
    back = cv2.projectPoints(np.array([[ray[0, 0, 0], ray[0, 0, 1], 1.0]]), np.zeros(3), np.zeros(3), k, np.array(params[4:]))[0]
    src = cv2.imread(str(root / "images/im1.png")).astype(float)
    x, y = back[0, 0]
    assert 0 <= x < 63 and 0 <= y < 47
    expect = cv2.getRectSubPix(src.astype(np.float32), (1, 1), (float(x), float(y)))[0, 0]
    np.testing.assert_allclose(img[30, 40].astype(float), expect, atol=40)  # bilinear on noise: loose


def test_camera_params_rejects_unknown_model():
    with pytest.raises(ValueError, match="cams.txt camera 3: camera model FOV is not supported"):
        camera_params("FOV", np.zeros(5), "cams.txt camera 3")


def test_nerfstudio_opengl_axes_converted(tmp_path):
    res = generate_city(tmp_path / "city", "tiny", seed=0, styles=())
    cam0 = res.cameras[0]
    frames = []
    for c in res.cameras:
        gl = c.cam_to_world @ np.diag([1.0, -1.0, -1.0, 1.0])
        frames.append({"file_path": f"images/{c.name}", "transform_matrix": gl.tolist()})
    frames.append({"file_path": "images/view_0001.png"})  # no pose: skipped
    meta = {"camera_model": "OPENCV", "fl_x": cam0.fx, "fl_y": cam0.fy, "cx": cam0.cx, "cy": cam0.cy, "w": cam0.width, "h": cam0.height, "frames": frames}
    (res.root / "transforms.json").write_text(json.dumps(meta))
    assert detect_reader(res.root) == "nerfstudio"
    m = ingest("nerfstudio", res.root, tmp_path / "m")
    assert m.n_frames == len(res.cameras) and m.info["skipped"]["no_pose"] == 1
    np.testing.assert_allclose(m.cam_to_world(), np.stack([c.cam_to_world for c in res.cameras]), atol=1e-9)
    # OpenCV +Z looks at the scene: the orbit cameras look down at the town
    assert (m.cam_to_world()[:8, 2, 2] < 0).all()
    meta["frames"][0]["transform_matrix"][0][0] = float("nan")
    (res.root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"transforms\.json frames\[0\] \(images/view_0000\.png\): pose contains NaN"):
        ingest("nerfstudio", res.root, tmp_path / "m2")
    (res.root / "transforms.json").write_text('{"frames": [\n  {"file_path": }\n]}')
    with pytest.raises(ValueError, match=r"transforms\.json line 2: invalid JSON"):
        ingest("nerfstudio", res.root, tmp_path / "m3")
