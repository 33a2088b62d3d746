"""Distorted cameras undistorted to pinhole at ingest (issue 20, item 2).

A tiny COLMAP text model per test: four cameras (OPENCV, SIMPLE_RADIAL,
RADIAL, FULL_OPENCV, realistic barrel strengths), two images each, a few
hundred 3D points whose POINTS2D are their exact distorted projections.
Images are rendered as blobs at those keypoints, label maps as a checker
of label ids, depth maps as a field of distinct values.
"""

from __future__ import annotations

import importlib
import json

import cv2
import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from fpgs_flow.data.ingest import ingest
from fpgs_flow.data.manifest import load_manifest

W, H = 160, 120
CAMERAS = {  # id: (model, COLMAP params)
    1: ("OPENCV", [140.0, 138.0, 81.3, 59.2, -0.28, 0.09, 0.0012, -0.0009]),
    2: ("SIMPLE_RADIAL", [135.0, 80.0, 60.0, -0.12]),
    3: ("RADIAL", [130.0, 79.5, 61.0, -0.22, 0.05]),
    4: ("FULL_OPENCV", [128.0, 129.0, 80.5, 59.5, -0.3, 0.11, 0.0008, 0.0005, -0.015, 0.02, 0.004, -0.001]),
}
LABELS = np.array([0, 7, 11, 26], np.uint8)
MARK = 4  # every 4th 3D point is drawn as a blob
CRIT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 300, 1e-14)


def _k_dist(model, p):
    """K (pixel centres at +0.5, as COLMAP and the manifest) and OpenCV coefficients."""
    one_f = model in ("SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")
    k = np.array([[p[0], 0, p[1]], [0, p[0], p[2]], [0, 0, 1.0]]) if one_f else np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        return k, np.array([p[3], p[4] if model == "RADIAL" else 0.0, 0.0, 0.0])
    # the refused models' images are only drawn (as a pinhole would see them)
    return k, np.array(p[4:]) if model in ("OPENCV", "FULL_OPENCV") else np.zeros(4)


def _undistort_pts(pts, k, dist, p):
    src = np.asarray(pts, np.float64).reshape(-1, 1, 2)
    it = getattr(cv2, "undistortPointsIter", None)
    if it is not None:
        return it(src, k, dist, R=np.eye(3), P=p, criteria=CRIT).reshape(-1, 2)
    return cv2.undistortPoints(src, k, dist, R=np.eye(3), P=p, criteria=CRIT).reshape(-1, 2)


def _pose(i):
    yaw = 0.06 * (i - 3.5)
    r = cv2.Rodrigues(np.array([0.02 * (i % 3 - 1), yaw, 0.0]))[0]
    centre = np.array([0.25 * (i - 3.5), 0.1 * (i % 2), 0.0])
    return r, -r @ centre  # cam_from_world


def _render(kps):
    """Distorted image: a Gaussian blob (sigma 1.1 px) at every keypoint."""
    jj, ii = np.mgrid[0:H, 0:W]
    u, v = ii + 0.5, jj + 0.5
    img = np.full((H, W), 12.0)
    for x, y in kps:
        x0, y0 = int(x), int(y)
        sl = (slice(max(0, y0 - 5), y0 + 6), slice(max(0, x0 - 5), x0 + 6))
        img[sl] += 230.0 * np.exp(-((u[sl] - x) ** 2 + (v[sl] - y) ** 2) / (2 * 1.1**2))
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _num(v) -> str:
    return repr(float(v))  # exact round trip through the text model


def _build(root, cameras=CAMERAS, n_points=400, seed=0):
    """Write the text model, images, label and depth maps; returns the truth."""
    rng = np.random.default_rng(seed)
    xyz = np.stack([rng.uniform(-4.5, 4.5, n_points), rng.uniform(-3.2, 3.2, n_points), rng.uniform(4.0, 8.0, n_points)], 1)
    for d in ("images", "semantics", "depths", "sparse/0"):
        (root / d).mkdir(parents=True, exist_ok=True)
    images, obs = [], {}
    for i in range(2 * len(cameras)):
        cid = sorted(cameras)[i // 2]
        model, params = cameras[cid]
        k, dist = _k_dist(model, params)
        r, t = _pose(i)
        cam = xyz @ r.T + t
        n = cam[:, :2] / cam[:, 2:]
        kp = cv2.projectPoints(xyz, cv2.Rodrigues(r)[0], t, k, dist)[0].reshape(-1, 2)
        ok = (cam[:, 2] > 0) & (np.abs(n[:, 0]) < 1.0) & (np.abs(n[:, 1]) < 0.8)
        ok &= (kp[:, 0] > 2) & (kp[:, 0] < W - 2) & (kp[:, 1] > 2) & (kp[:, 1] < H - 2)
        ids = np.flatnonzero(ok)
        name = f"im{i:02d}.png"
        cv2.imwrite(str(root / "images" / name), _render(kp[ids[ids % MARK == 0]]))  # blobs: every MARK-th point
        jj, ii = np.mgrid[0:H, 0:W]
        cv2.imwrite(str(root / "semantics" / name), LABELS[(ii // 9 + jj // 7) % 4])
        np.save(root / "depths" / f"im{i:02d}.npy", (3.0 + 0.001 * (jj * W + ii)).astype(np.float32))
        images.append((i + 1, r, t, cid, name, ids, kp[ids]))
        for j, pid in enumerate(ids):
            obs.setdefault(int(pid), []).append((i + 1, j))
    with open(root / "sparse/0/cameras.txt", "w") as f:
        f.write("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for cid, (model, params) in cameras.items():
            f.write(f"{cid} {model} {W} {H} {' '.join(map(_num, params))}\n")
    with open(root / "sparse/0/images.txt", "w") as f:
        f.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for iid, r, t, cid, name, ids, kp in images:
            qx, qy, qz, qw = pycolmap.Rotation3d(r).quat
            f.write(f"{iid} {' '.join(map(_num, [qw, qx, qy, qz, *t]))} {cid} {name}\n")
            f.write(" ".join(f"{_num(x)} {_num(y)} {pid + 1}" for (x, y), pid in zip(kp, ids)) + "\n")
    with open(root / "sparse/0/points3D.txt", "w") as f:
        f.write("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        for pid, track in sorted(obs.items()):
            x, y, z = xyz[pid]
            f.write(f"{pid + 1} {_num(x)} {_num(y)} {_num(z)} 200 200 200 0.0 {' '.join(f'{a} {b}' for a, b in track)}\n")
    return root


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = _build(tmp_path_factory.mktemp("undist") / "ds")
    m = ingest("colmap", root, root.parent / "m", cache_dir=root.parent / "m" / "undistorted")
    return root, m


def _intr(row):
    return np.array([[row["fx"], 0, row["cx"]], [0, row["fy"], row["cy"]], [0, 0, 1.0]])


def test_points_project_onto_undistorted_keypoints(scene):
    root, m = scene
    rec = pycolmap.Reconstruction(str(root / "sparse/0"))
    assert m.info["undistorted"] is True and m.root == (root.parent / "m" / "undistorted").resolve()
    assert (m.path / m.info["source_root"]).resolve() == root.resolve()  # stored absolute or relative to the manifest
    worst = {}
    for row, c2w in zip(m.frame_rows(), m.cam_to_world()):
        assert row["camera_model"] == "PINHOLE" and row["distortion"] == []
        im = next(i for i in rec.images.values() if i.name == row["frame_id"])
        cam = rec.cameras[im.camera_id]
        k, dist = _k_dist(cam.model_name, list(cam.params))
        pts = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        kps, xyz = np.array([a for a, _ in pts]), np.array([b for _, b in pts])
        assert len(kps) > 100  # a few hundred observations per image
        new_k = _intr(row)
        w2c = np.linalg.inv(c2w)
        cam_pts = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        proj = cam_pts @ new_k.T
        proj = proj[:, :2] / proj[:, 2:]
        want = _undistort_pts(kps, k, dist, new_k)
        err = np.linalg.norm(proj - want, axis=1).max()
        worst[cam.model_name] = max(worst.get(cam.model_name, 0.0), float(err))
        assert err < 0.5, (row["frame_id"], cam.model_name, err)
    assert set(worst) == {"OPENCV", "SIMPLE_RADIAL", "RADIAL", "FULL_OPENCV"}
    print("max |projection - undistortPoints| px:", {k: f"{v:.2e}" for k, v in worst.items()})


def test_undistorted_images_put_the_points_where_the_intrinsics_say(scene):
    """Blob centroids in the undistorted images against the pinhole
    projections of their 3D points (isolated blobs only)."""
    root, m = scene
    rec = pycolmap.Reconstruction(str(root / "sparse/0"))
    worst = {}
    for row, c2w in zip(m.frame_rows(), m.cam_to_world()):
        img = cv2.imread(str(m.root / row["image_path"]), cv2.IMREAD_GRAYSCALE).astype(np.float64) - 12.0
        im = next(i for i in rec.images.values() if i.name == row["frame_id"])
        marks = [p for p in im.points2D if (p.point3D_id - 1) % MARK == 0]
        kps = np.array([p.xy for p in marks])
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in marks])
        w2c = np.linalg.inv(c2w)
        proj = (xyz @ w2c[:3, :3].T + w2c[:3, 3]) @ _intr(row).T
        proj = proj[:, :2] / proj[:, 2:]
        gap = np.linalg.norm(kps[:, None] - kps[None], axis=2) + np.eye(len(kps)) * 1e9
        errs = []
        for q, g in zip(proj, gap.min(1)):
            x, y = int(q[0]), int(q[1])
            if g < 10 or not (5 <= x < W - 5 and 5 <= y < H - 5):
                continue
            win = np.clip(img[y - 3:y + 4, x - 3:x + 4], 0, None)
            jj, ii = np.mgrid[y - 3:y + 4, x - 3:x + 4]
            c = np.array([(win * (ii + 0.5)).sum(), (win * (jj + 0.5)).sum()]) / win.sum()
            errs.append(np.linalg.norm(c - q))
        name = rec.cameras[im.camera_id].model_name
        assert len(errs) >= 10
        worst[name] = max(worst.get(name, 0.0), max(errs))
    assert max(worst.values()) < 0.3, worst
    print("max |blob centroid - pinhole projection| px:", {k: f"{v:.3f}" for k, v in worst.items()})


def test_labels_and_depth_by_nearest_neighbour(scene):
    root, m = scene
    for row in m.frame_rows():
        src_lab = cv2.imread(str(root / "semantics" / row["frame_id"]), cv2.IMREAD_UNCHANGED)
        lab = cv2.imread(str(m.root / row["semantic_path"]), cv2.IMREAD_UNCHANGED)
        assert lab.shape == src_lab.shape and set(np.unique(lab)) <= set(LABELS.tolist())  # no new label values
        assert not np.array_equal(lab, src_lab)  # it was remapped
        src_dep = np.load(root / "depths" / row["frame_id"].replace(".png", ".npy"))
        dep = np.load(m.root / row["depth_path"])
        assert dep.dtype == np.float32 and np.isin(dep, src_dep).all()  # values picked, never blended
        # the pixel each output pixel takes is the one its ray hits in the distorted image
        model, params = CAMERAS[int(row["camera"])]
        k, dist = _k_dist(model, params)
        jj, ii = np.mgrid[0:H, 0:W]
        q = np.stack([ii.ravel() + 0.5, jj.ravel() + 0.5, np.ones(ii.size)], 1) @ np.linalg.inv(_intr(row)).T
        s = cv2.projectPoints(q, np.zeros(3), np.zeros(3), k, dist)[0].reshape(-1, 2)
        clear = (np.abs(s - np.round(s)) > 0.02).all(1)
        si = np.clip(np.floor(s).astype(int), 0, [W - 1, H - 1])
        agree = (lab.ravel() == src_lab[si[:, 1], si[:, 0]])[clear].mean()
        assert agree > 0.999, (row["frame_id"], agree)
        assert (dep.ravel() == src_dep[si[:, 1], si[:, 0]])[clear].mean() > 0.999


def test_new_intrinsics_keep_size_and_aspect_and_fill_every_pixel(scene):
    root, m = scene
    for row in m.frame_rows():
        model, params = CAMERAS[int(row["camera"])]
        k, dist = _k_dist(model, params)
        assert (row["width"], row["height"]) == (W, H)
        assert row["fx"] / row["fy"] == pytest.approx(k[0, 0] / k[1, 1], rel=1e-9)
        jj, ii = np.mgrid[0:H, 0:W]
        q = np.stack([ii.ravel() + 0.5, jj.ravel() + 0.5, np.ones(ii.size)], 1) @ np.linalg.inv(_intr(row)).T
        s = cv2.projectPoints(q, np.zeros(3), np.zeros(3), k, dist)[0].reshape(-1, 2)
        # every output pixel centre samples inside the source's pixel centres (no border)
        assert s[:, 0].min() >= 0.5 - 1e-3 and s[:, 0].max() <= W - 0.5 + 1e-3
        assert s[:, 1].min() >= 0.5 - 1e-3 and s[:, 1].max() <= H - 0.5 + 1e-3
        # and it is the widest such view along one axis (alpha = 0: tight)
        span = max(s[:, 0].min() - 0.5, W - 0.5 - s[:, 0].max()), max(s[:, 1].min() - 0.5, H - 0.5 - s[:, 1].max())
        assert min(span) < 0.05


def test_carry_keeps_coefficients_full_opencv_included(tmp_path):
    root = _build(tmp_path / "ds", n_points=60)
    m = ingest("colmap", root, tmp_path / "m", undistort="carry")
    assert m.info["undistorted"] is False and m.root == root.resolve()
    by_cam = {r["camera"]: r for r in m.frame_rows()}
    for cid, (model, params) in CAMERAS.items():
        r = by_cam[str(cid)]
        k, dist = _k_dist(model, params)
        assert r["camera_model"] == "OPENCV"
        np.testing.assert_allclose(r["distortion"], dist)
        np.testing.assert_allclose([r["fx"], r["fy"], r["cx"], r["cy"]], [k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    assert len(by_cam["4"]["distortion"]) == 8
    assert not (tmp_path / "m" / "undistorted").exists()


def test_second_ingest_reuses_cached_files_and_redoes_changed_ones(tmp_path):
    root = _build(tmp_path / "ds", cameras={1: CAMERAS[1], 4: CAMERAS[4]}, n_points=80)
    out = tmp_path / "m"
    first = ingest("colmap", root, out, cache_dir=out / "undistorted")
    n_files = 4 * 3  # 4 images, each with a label and a depth map
    assert first.info["undistorted_files"] == {"written": n_files, "reused": 0}
    files = sorted((out / "undistorted").rglob("*.*"))
    stamps = {f: f.stat().st_mtime_ns for f in files}
    second = ingest("colmap", root, out, cache_dir=out / "undistorted")
    assert second.info["undistorted_files"] == {"written": 0, "reused": n_files}
    assert {f: f.stat().st_mtime_ns for f in files} == stamps
    assert second.frame_rows() == first.frame_rows()
    # an edited source image is redone, alone
    img = cv2.imread(str(root / "images/im00.png"))
    cv2.imwrite(str(root / "images/im00.png"), 255 - img)
    third = ingest("colmap", root, out, cache_dir=out / "undistorted")
    assert third.info["undistorted_files"] == {"written": 1, "reused": n_files - 1}
    got = cv2.imread(str(out / "undistorted/images/im00.png"))
    assert abs(float(got.mean()) - (255 - float(cv2.imread(str(out / "undistorted/images/im01.png")).mean()))) < 40
    # changed intrinsics redo that camera's files (and give other intrinsics)
    cams = root / "sparse/0/cameras.txt"
    cams.write_text(cams.read_text().replace("-0.28 ", "-0.2 "))
    fourth = ingest("colmap", root, out, cache_dir=out / "undistorted")
    assert fourth.info["undistorted_files"] == {"written": 6, "reused": 6}
    assert fourth.frame_rows()[0]["fx"] != third.frame_rows()[0]["fx"]


def _one_line(msg: str) -> str:
    assert "\n" not in msg.strip() and "Traceback" not in msg
    return msg


@pytest.mark.parametrize("model, params", [
    ("OPENCV_FISHEYE", [120.0, 120.0, 80.0, 60.0, 0.05, 0.01, 0.0, 0.0]),
    ("SIMPLE_RADIAL_FISHEYE", [120.0, 80.0, 60.0, 0.05]),
    ("RADIAL_FISHEYE", [120.0, 80.0, 60.0, 0.05, 0.01]),
    ("FOV", [120.0, 120.0, 80.0, 60.0, 0.9]),
    ("THIN_PRISM_FISHEYE", [120.0, 120.0, 80.0, 60.0] + [0.01] * 8),
])
def test_fisheye_and_other_models_refused_in_one_line(tmp_path, model, params):
    root = _build(tmp_path / "ds", cameras={1: CAMERAS[1], 5: (model, params)}, n_points=40)
    with pytest.raises(ValueError) as e:
        ingest("colmap", root, tmp_path / "m")
    msg = _one_line(str(e.value))
    assert f"sparse/0/cameras.txt camera 5: camera model {model} is not supported" in msg
    assert "image_undistorter" in msg and str(root / "images") in msg
    assert not (tmp_path / "m" / "frames.parquet").exists()


def test_fisheye_refused_by_the_cli_without_traceback(tmp_path):
    from fpgs_flow.cli.app import app

    root = _build(tmp_path / "ds", cameras={3: ("OPENCV_FISHEYE", [120.0, 120.0, 80.0, 60.0, 0.05, 0.01, 0.0, 0.0])}, n_points=40)
    r = CliRunner().invoke(app, ["ingest", "colmap", str(root), "--out", str(tmp_path / "m")])
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.output, r.output
    assert "cameras.txt camera 3: camera model OPENCV_FISHEYE is not supported" in lines[0] and "image_undistorter" in lines[0]


def test_kitti360_fisheye_cameras_refused(tmp_path):
    from fpgs_flow.data.kitti360 import read_kitti360

    for cam in ("02", "3"):
        with pytest.raises(ValueError) as e:
            read_kitti360(tmp_path, "2013_05_28_drive_0000_sync", cameras=("00", cam))
        msg = _one_line(str(e.value))
        assert f"calibration/image_{cam.zfill(2)}.yaml: KITTI-360 camera {cam.zfill(2)} is a fisheye camera (MEI model)" in msg
        assert "cameras 00, 01" in msg
    with pytest.raises(ValueError, match="camera '04' is not a KITTI-360 perspective camera"):
        read_kitti360(tmp_path, "s", cameras=("04",))


def _nerfstudio(root, **cam):
    """transforms.json over the COLMAP scene's OPENCV camera images (OpenGL c2w)."""
    model, params = CAMERAS[1]
    frames = []
    for i in (0, 1):
        r, t = _pose(i)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = r.T, -r.T @ t
        frames.append({"file_path": f"images/im{i:02d}.png", "semantic_file_path": f"semantics/im{i:02d}.png",
                       "transform_matrix": (c2w @ np.diag([1.0, -1, -1, 1])).tolist()})
    meta = {"camera_model": "OPENCV", "fl_x": params[0], "fl_y": params[1], "cx": params[2], "cy": params[3], "w": W, "h": H,
            "k1": params[4], "k2": params[5], "p1": params[6], "p2": params[7], "frames": frames, **cam}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def test_nerfstudio_opencv_undistorted_like_colmap(tmp_path):
    root = _build(tmp_path / "ds", cameras={1: CAMERAS[1]}, n_points=200)
    col = ingest("colmap", root, tmp_path / "mc", cache_dir=tmp_path / "mc/undistorted")
    ns = ingest("nerfstudio", _nerfstudio(root), tmp_path / "mn", cache_dir=tmp_path / "mn/undistorted")
    assert ns.info["undistorted"] is True and (ns.path / ns.info["source_root"]).resolve() == root.resolve()
    for a, b in zip(col.frame_rows(), ns.frame_rows()):
        assert b["camera_model"] == "PINHOLE" and b["distortion"] == []
        np.testing.assert_allclose([b[k] for k in ("fx", "fy", "cx", "cy")], [a[k] for k in ("fx", "fy", "cx", "cy")], rtol=1e-12)
        assert np.array_equal(cv2.imread(str(ns.root / b["image_path"])), cv2.imread(str(col.root / a["image_path"])))
        lab = cv2.imread(str(ns.root / b["semantic_path"]), cv2.IMREAD_UNCHANGED)
        assert set(np.unique(lab)) <= set(LABELS.tolist())
    np.testing.assert_allclose(ns.cam_to_world(), col.cam_to_world(), atol=1e-9)
    carried = ingest("nerfstudio", root, tmp_path / "mk", undistort="carry")
    np.testing.assert_allclose(carried.frame_rows()[0]["distortion"], CAMERAS[1][1][4:])


@pytest.mark.parametrize("model", ["OPENCV_FISHEYE", "EQUIRECTANGULAR"])
def test_nerfstudio_models_refused_in_one_line(tmp_path, model):
    root = _nerfstudio(_build(tmp_path / "ds", cameras={1: CAMERAS[1]}, n_points=40), camera_model=model)
    with pytest.raises(ValueError) as e:
        ingest("nerfstudio", root, tmp_path / "m")
    msg = _one_line(str(e.value))
    assert f"transforms.json frames[0] (images/im00.png) camera 0: camera model {model} is not supported" in msg
    root = _nerfstudio(root, k4=0.01)
    with pytest.raises(ValueError, match=r"transforms\.json frames\[0\] \(images/im00\.png\): k4 = 0\.01 cannot be read"):
        ingest("nerfstudio", root, tmp_path / "m")


def test_ingest_stage_undistorts_by_default(tmp_path):
    from fpgs_flow.engine import StageContext

    stage = importlib.import_module("stages.ingest")
    assert stage.IngestParams().undistort == "opencv"
    root = _build(tmp_path / "ds", cameras={2: CAMERAS[2]}, n_points=60)
    out = tmp_path / "task"
    out.mkdir()
    ctx = StageContext(stage_name="ingest", params=stage.IngestParams(), inputs={}, out_dir=out, partition={},
                       dataset={"root": str(root), "reader": "colmap"})
    stage.ingest(ctx)
    m = load_manifest(ctx.output("manifest"))
    assert m.info["undistorted"] is True and m.root == (out / "manifest" / "undistorted").resolve()
    assert all(r["camera_model"] == "PINHOLE" for r in m.frame_rows())
    assert all((m.root / r["image_path"]).is_file() for r in m.frame_rows())
    with pytest.raises(ValueError):
        stage.IngestParams(undistort="bogus")


def test_pipeline_ingest_artifact_holds_the_undistorted_files(tmp_path):
    """Through the engine: the artifact is committed from a temporary folder,
    so the manifest must find its undistorted files in the final one; a
    second run is cached, --force ingest rebuilds the same frames."""
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    _build(tmp_path / "ds", cameras={1: CAMERAS[1], 3: CAMERAS[3]}, n_points=80)
    (tmp_path / "pipeline.yaml").write_text("workspace: .fpgs\ndataset: ds\nstages:\n  - name: ingest\n    uses: ingest\n")
    first = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert first.ok
    (art,) = [p.parent for p in (tmp_path / ".fpgs/artifacts/ingest").rglob("dataset.json")]
    m = load_manifest(art)
    assert m.info["undistorted"] is True and m.root == (art / "undistorted").resolve()
    assert ".tmp-" not in (art / "dataset.json").read_text()
    for r in m.frame_rows():
        assert r["camera_model"] == "PINHOLE" and (m.root / r["image_path"]).is_file() and (m.root / r["semantic_path"]).is_file()
    second = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert len(second.ids("cached")) == 1
    forced = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"), force=["ingest"])
    assert forced.ok and load_manifest(art).frame_rows() == m.frame_rows()


def test_distortion_that_folds_inside_the_image_is_refused(tmp_path):
    # r (1 - 0.6 r^2) peaks at r_d = 0.5, but the corners sit at r_d = 1: no undistorted ray reaches them
    root = _build(tmp_path / "ds", cameras={2: ("SIMPLE_RADIAL", [100.0, 80.0, 60.0, -0.6])}, n_points=40)
    with pytest.raises(ValueError) as e:
        ingest("colmap", root, tmp_path / "m")
    msg = _one_line(str(e.value))
    assert "cameras.txt camera 2 (SIMPLE_RADIAL): distortion [-0.6, 0.0, 0.0, 0.0] cannot be inverted over the image" in msg
