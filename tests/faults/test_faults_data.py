"""Hostile data files (issue 37, item 7 and the NaN pose of item 10): .ply
scenes with NaN, inf, misdeclared byte order or a body longer than its
header; COLMAP models with impossible intrinsics, truncated or corrupt
binary files and NaN frame poses; nerfstudio and KITTI-360 intrinsics.
Each is refused through the CLI in one line naming the file (and the
record and field), with the data commands' exit code 1 and no traceback,
in well under 2 s, and nothing is written."""

from __future__ import annotations

import json
import os
import resource
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.gaussians.ply import import_ply, ply_header, ply_property_names

FAILED = 1  # a data command that refuses its input (README: 1 failed, 2 usage)
N = 100


def _one_line_error(result, *fragments: str, seconds: float | None = None) -> str:
    """The CLI refused in one line (exit 1, no traceback) holding every fragment."""
    out = result.output.strip()
    assert result.exit_code == FAILED and isinstance(result.exception, SystemExit), out
    lines = [ln for ln in out.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in out, out
    for f in fragments:
        assert f in lines[0], lines[0]
    if seconds is not None:
        assert seconds < 2.0, f"took {seconds:.2f} s: {lines[0]}"
    return lines[0]


def _invoke(args: list[str]):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    r = CliRunner().invoke(app, args)
    return r, time.perf_counter() - t0


# ---------------------------------------------------------------------------- .ply


def _rows(n: int = N, degree: int = 1) -> tuple[list[str], np.ndarray]:
    names = ply_property_names(degree, True)
    rows = np.random.default_rng(0).normal(size=(n, len(names))).astype("<f4")
    return names, rows


def _ply(path: Path, names: list[str], rows: np.ndarray, fmt: bytes = b"binary_little_endian", n: int | None = None) -> Path:
    header = ply_header(len(rows) if n is None else n, names).replace(b"binary_little_endian", fmt)
    path.write_bytes(header + rows.tobytes())
    return path


def test_valid_ply_imports(tmp_path):
    names, rows = _rows()
    r, _ = _invoke(["import-ply", str(_ply(tmp_path / "ok.ply", names, rows)), "--out", str(tmp_path / "store")])
    assert r.exit_code == 0 and f"imported {N} Gaussians" in r.output, r.output


def test_ply_with_nan_and_inf_rows_is_refused_naming_property_and_count(tmp_path):
    names, rows = _rows()
    rows[3:60, names.index("x")] = np.nan
    rows[5, names.index("opacity")] = np.inf
    rows[70, names.index("f_rest_4")] = -np.inf
    ply = _ply(tmp_path / "nan.ply", names, rows)
    r, dt = _invoke(["import-ply", str(ply), "--out", str(tmp_path / "store")])
    line = _one_line_error(r, str(ply), f"58 of {N} rows", "first at row 3", "'x' is NaN or infinite in 57 rows",
                           "'opacity' is NaN or infinite in 1 row", "'f_rest_4'", "no row is dropped", seconds=dt)
    print(line)
    assert not (tmp_path / "store").exists()


def test_ascii_ply_with_nan_is_refused(tmp_path):
    names, rows = _rows(4, degree=0)
    rows[2, names.index("scale_1")] = np.nan
    header = ply_header(4, names).replace(b"binary_little_endian", b"ascii")
    body = "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in rows)
    ply = tmp_path / "ascii.ply"
    ply.write_bytes(header + body.encode())
    r, dt = _invoke(["import-ply", str(ply), "--out", str(tmp_path / "store")])
    _one_line_error(r, str(ply), "1 of 4 rows", "'scale_1' is NaN or infinite in 1 row", seconds=dt)


@pytest.mark.parametrize(("body", "declared", "reads_as"), [("<", b"binary_big_endian", "little"),
                                                            (">", b"binary_little_endian", "big")])
def test_body_in_the_other_byte_order_is_refused_with_the_cause(tmp_path, body, declared, reads_as):
    names, rows = _rows(57)
    ply = _ply(tmp_path / "swapped.ply", names, rows.astype(f"{body}f4"), fmt=declared)
    r, dt = _invoke(["import-ply", str(ply), "--out", str(tmp_path / "store")])
    _one_line_error(r, str(ply), f"reads as {reads_as}-endian data", f"'format {declared.decode()}'", seconds=dt)
    assert not (tmp_path / "store").exists()


def test_implausible_magnitudes_are_refused(tmp_path):
    names, rows = _rows()
    rows[7, names.index("scale_2")] = 200.0  # exp(200) overflows
    rows[9, names.index("y")] = 3e20
    ply = _ply(tmp_path / "big.ply", names, rows)
    r, dt = _invoke(["import-ply", str(ply), "--out", str(tmp_path / "store")])
    _one_line_error(r, str(ply), f"2 of {N} rows", "'y' is beyond 1e+08 in 1 row (up to 3e+20)",
                    "'scale_2' is beyond 88 in 1 row", seconds=dt)


def test_body_longer_than_the_header_declares_is_refused(tmp_path):
    names, rows = _rows()
    ply = _ply(tmp_path / "long.ply", names, rows, n=N - 3)  # three rows more than declared
    r, dt = _invoke(["import-ply", str(ply), "--out", str(tmp_path / "store")])
    _one_line_error(r, str(ply), f"{3 * 4 * len(names)} bytes follow the data its header declares", "vertex: 97", seconds=dt)


def test_every_import_path_refuses_the_same_rows(tmp_path):
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.importers import import_scene

    names, rows = _rows()
    rows[11, names.index("rot_2")] = np.nan
    ply = _ply(tmp_path / "nan.ply", names, rows)
    for call in (lambda: import_ply(ply, tmp_path / "a"), lambda: import_scene(ply, tmp_path / "b", "gsplat"),
                 lambda: import_scene(ply, tmp_path / "c", "nerfstudio")):
        with pytest.raises(UserInputError, match=r"nan\.ply: 1 of 100 rows .*'rot_2' is NaN or infinite in 1 row"):
            call()
    assert not any((tmp_path / x).exists() for x in "abc")


def test_the_writers_refuse_what_the_importer_refuses(tmp_path):
    import torch

    from fpgs_flow.errors import UserInputError
    from fpgs_flow.gaussians.ply import write_tensors_ply
    from fpgs_flow.gaussians.tensors import GaussianTensors

    names, rows = _rows()
    store = import_ply(_ply(tmp_path / "ok.ply", names, rows), tmp_path / "store")
    g = GaussianTensors.from_store(store)
    means = g.means.clone()
    means[4:6, 1] = float("nan")
    bad = GaussianTensors(means=means, quats=g.quats, log_scales=g.log_scales, opacity_logits=g.opacity_logits, sh=g.sh)
    with pytest.raises(UserInputError, match=r"2 of 100 rows .*'means' is NaN or infinite in 2 rows"):
        write_tensors_ply(bad, tmp_path / "bad.ply")
    assert not (tmp_path / "bad.ply").exists()
    bad.to_store(tmp_path / "bad_store")
    r, _ = _invoke(["export", str(tmp_path / "bad_store"), "--ply", str(tmp_path / "out.ply")])
    _one_line_error(r, f"{tmp_path / 'bad_store'}: not exported as a .ply", "'means' is NaN or infinite in 2 rows")
    assert not (tmp_path / "out.ply").exists() and not list(tmp_path.glob(".out.ply*"))
    assert torch.isfinite(g.means).all()  # the source store was not touched


def test_import_scene_stage_fails_in_one_line(tmp_path):
    names, rows = _rows()
    rows[20:23, names.index("z")] = np.nan
    root = _colmap_dataset(tmp_path / "ds", "bin")
    _ply(tmp_path / "trained.ply", names, rows)
    (tmp_path / "ds.yaml").write_text("name: t\nreader: colmap\nroot: ds\nscene:\n  ply: trained.ply\n  format: inria\n")
    (tmp_path / "pipeline.yaml").write_text(
        "workspace: ws\ndataset: ds.yaml\nstages:\n  - {name: ingest, uses: ingest}\n"
        "  - {name: import_scene, uses: import_scene, inputs: {manifest: ingest.manifest}, params: {registration_views: 0}}\n")
    assert root.is_dir()
    run = subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "run", str(tmp_path / "pipeline.yaml"), "--no-progress"],
                         capture_output=True, text=True, timeout=300, env={**os.environ, "FPGS_FLOW_VERBOSE": "", "COLUMNS": "1000"})
    out = run.stdout + run.stderr
    assert run.returncode == 1 and "Traceback" not in out, out
    failed = [ln for ln in out.splitlines() if ln.strip().startswith("failed import_scene[_]:")]
    assert failed and all("trained.ply: 3 of 100 rows" in ln and "'z' is NaN or infinite in 3 rows" in ln for ln in failed), out


# ---------------------------------------------------------------------------- COLMAP

W, H = 8, 6


def _colmap_dataset(root: Path, fmt: str) -> Path:
    """A 3-image COLMAP dataset (PINHOLE 8x6, 4 points seen by every image)
    in ``fmt`` ('bin' or 'txt'), written through pycolmap as COLMAP 3.12 does
    (rigs and frames included)."""
    import cv2
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[6.0, 6.0, 4.0, 3.0], camera_id=1))
    (root / "images").mkdir(parents=True)
    kps = np.array([[1.5, 1.5], [6.5, 1.5], [1.5, 4.5], [6.5, 4.5]])
    for i in range(3):
        name = f"im{i}.png"
        cv2.imwrite(str(root / "images" / name), np.full((H, W, 3), 40 * i, np.uint8))
        img = pycolmap.Image(name=name, keypoints=kps, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([0.1 * i, 0.0, 4.0])))
    for k in range(4):
        track = pycolmap.Track([pycolmap.TrackElement(i + 1, k) for i in range(3)])
        rec.add_point3D(np.array([k - 1.5, 0.5 * k, 1.0]), track, np.array([200, 100, 50], np.uint8))
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    rec.write_binary(str(model)) if fmt == "bin" else rec.write_text(str(model))
    return root


@pytest.fixture(scope="module")
def colmap_bin(tmp_path_factory) -> Path:
    return _colmap_dataset(tmp_path_factory.mktemp("cb") / "ds", "bin")


@pytest.fixture(scope="module")
def colmap_txt(tmp_path_factory) -> Path:
    return _colmap_dataset(tmp_path_factory.mktemp("ct") / "ds", "txt")


def _copy(src: Path, tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(src, root)
    return root


def _poke(f: Path, offset: int, fmt: str, *values: object) -> None:
    b = bytearray(f.read_bytes())
    struct.pack_into(fmt, b, offset, *values)
    f.write_bytes(bytes(b))


def _cut(f: Path, keep: int) -> None:
    b = f.read_bytes()
    f.write_bytes(b[:keep] if keep >= 0 else b[:len(b) + keep])


CAM = 8 + 4 + 4 + 8 + 8  # cameras.bin: the first camera's parameters (u64 count, u32 id, i32 model, u64 w, u64 h)
FRAME = 4 + 4 + 56 + 4 + 16  # frames.bin: one frame with one data id
IMAGE0 = 8  # images.bin: the first image record
POINT = 51 + 3 * 8  # points3D.bin: one point with a 3-element track
BINARY_CASES = [
    # (file, edit, fragments of the one line)
    ("cameras.bin", lambda f: _poke(f, CAM, "<d", -6.0), ["cameras.bin camera 1", "focal length fx is -6"]),
    ("cameras.bin", lambda f: _poke(f, CAM + 8, "<d", 0.0), ["cameras.bin camera 1", "focal length fy is 0"]),
    ("cameras.bin", lambda f: _poke(f, CAM + 16, "<d", -4.0), ["cameras.bin camera 1", "principal point cx is -4"]),
    ("cameras.bin", lambda f: _poke(f, CAM + 24, "<d", float("nan")), ["cameras.bin camera 1", "(cy is nan)"]),
    ("cameras.bin", lambda f: _poke(f, 16, "<Q", 0), ["cameras.bin camera 1", "image width is 0"]),
    ("cameras.bin", lambda f: _poke(f, 24, "<q", -6), ["cameras.bin camera 1", "image height is 1.84467e+19"]),
    ("cameras.bin", lambda f: _poke(f, 12, "<i", 99), ["cameras.bin camera 1", "unknown camera model id 99"]),
    ("cameras.bin", lambda f: _cut(f, CAM + 8), ["cameras.bin: truncated", "inside the PINHOLE parameters of camera 1"]),
    ("cameras.bin", lambda f: _poke(f, 0, "<Q", 10**15), ["cameras.bin: the file declares 1000000000000000 cameras"]),
    ("cameras.bin", lambda f: f.write_bytes(f.read_bytes() + b"\0" * 5), ["cameras.bin: 5 bytes follow the last of its 1 cameras"]),
    ("rigs.bin", lambda f: _cut(f, 12), ["rigs.bin: the file declares 1 rigs"]),
    ("frames.bin", lambda f: _cut(f, -4), ["frames.bin: frame 3 declares 1 data ids of at least 16 bytes, but only 12"]),
    ("frames.bin", lambda f: _poke(f, 8 + FRAME + 8, "<d", float("nan")),
     ["frames.bin frame 2 (image 2): rig_from_world pose contains NaN"]),
    ("frames.bin", lambda f: _poke(f, 8 + FRAME + 8, "<4d", 0.0, 0.0, 0.0, 0.0),
     ["frames.bin frame 2 (image 2): rig_from_world pose has a zero rotation quaternion"]),
    ("images.bin", lambda f: _poke(f, IMAGE0 + 4 + 8 * 5, "<d", float("inf")), ["images.bin image 1 (im0.png): pose contains NaN"]),
    ("images.bin", lambda f: _poke(f, IMAGE0 + 4 + 56 + 4 + len("im0.png") + 1, "<Q", 10**12),
     ["images.bin: image 1 (im0.png) declares 1000000000000 2D points"]),
    ("images.bin", lambda f: _cut(f, -10), ["images.bin: image 3 (im2.png) declares 4 2D points", "only 86 bytes follow"]),
    ("images.bin", lambda f: _cut(f, 1), ["images.bin: truncated: the file ends at byte 1, inside the number of images"]),
    ("points3D.bin", lambda f: _cut(f, 8 + POINT * 2), ["points3D.bin: the file declares 4 3D points"]),
    ("points3D.bin", lambda f: _cut(f, -4), ["points3D.bin id 4: a track of 3 elements runs past the end of the file"]),
    ("points3D.bin", lambda f: _poke(f, 8 + 43, "<Q", 2**40), ["points3D.bin id 1: a track of 1099511627776 elements"]),
    ("points3D.bin", lambda f: _poke(f, 8 + 51, "<I", 77), ["points3D.bin id 1: its track names image 77"]),
    ("points3D.bin", lambda f: _poke(f, 8 + POINT + 51 + 4, "<I", 9), ["points3D.bin id 2: its track names 2D point 9 of image 1, which has 4"]),
]


@pytest.mark.parametrize(("name", "edit", "fragments"), BINARY_CASES,
                         ids=[f"{n}-{'-'.join(fr[-1].split()[:6])}" for n, _, fr in BINARY_CASES])
def test_hostile_binary_colmap_file_is_one_line(colmap_bin, tmp_path, name, edit, fragments):
    root = _copy(colmap_bin, tmp_path)
    edit(root / "sparse" / "0" / name)
    r, dt = _invoke(["ingest", "colmap", str(root), "--out", str(tmp_path / "m")])
    line = _one_line_error(r, str(root / "sparse" / "0" / name.split(".")[0]), *fragments, seconds=dt)
    assert not (tmp_path / "m" / "frames.parquet").exists(), line


def test_the_unedited_model_ingests(colmap_bin, colmap_txt, tmp_path):
    for i, src in enumerate((colmap_bin, colmap_txt)):
        r, _ = _invoke(["ingest", "colmap", str(src), "--out", str(tmp_path / f"m{i}")])
        assert r.exit_code == 0 and "3 frames" in r.output and "4 points" in r.output, r.output


def _address_space_cap() -> None:  # pragma: no cover - runs in the child
    resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))


@pytest.mark.parametrize("keep", [0.5, -5])
def test_truncated_points3d_is_refused_before_pycolmap_allocates(colmap_bin, tmp_path, keep):
    """pycolmap read a truncated points3D.bin's garbage track length and
    allocated until std::bad_alloc (50 s under an 8 GB cap): the command,
    under the same cap, now refuses it at once."""
    root = _copy(colmap_bin, tmp_path)
    f = root / "sparse" / "0" / "points3D.bin"
    _cut(f, int(f.stat().st_size * keep) if keep > 0 else keep)
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "ingest", "colmap", str(root), "--out", str(tmp_path / "m")],
                         capture_output=True, text=True, timeout=120, preexec_fn=_address_space_cap,
                         env={**os.environ, "FPGS_FLOW_VERBOSE": ""})
    seconds = time.perf_counter() - t0
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("error: ")]
    assert run.returncode == FAILED and len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    assert f"{f}" in lines[0] and ("declares" in lines[0] or "runs past the end" in lines[0]), lines[0]
    assert seconds < 30, seconds  # the interpreter's start included; the check itself is milliseconds


def _text_line(f: Path, first_field: str, fn) -> int:  # type: ignore[no-untyped-def]
    lines = f.read_text().splitlines()
    for n, line in enumerate(lines):
        if line.strip() and not line.startswith("#") and line.split()[0] == first_field:
            lines[n] = " ".join(fn(line.split()))
            f.write_text("\n".join(lines) + "\n")
            return n + 1
    raise AssertionError(f"{f}: no line {first_field}")


TEXT_CASES = [
    ("cameras.txt", "1", lambda p: p[:4] + ["-6"] + p[5:], "focal length fx is -6"),
    ("cameras.txt", "1", lambda p: p[:6] + ["0"] + p[7:], "principal point cx is 0"),
    ("cameras.txt", "1", lambda p: p[:2] + ["-8"] + p[3:], "image width is -8"),
    ("cameras.txt", "1", lambda p: p[:-1], "camera model PINHOLE takes 4 parameters (fx, fy, cx, cy), got 3"),
    ("frames.txt", "2", lambda p: p[:3] + ["nan"] + p[4:], "rig_from_world pose contains NaN"),
]


@pytest.mark.parametrize(("name", "record", "edit", "fragment"), TEXT_CASES, ids=[f"{c[0]}-{c[3][:24]}" for c in TEXT_CASES])
def test_hostile_text_colmap_file_names_its_line(colmap_txt, tmp_path, name, record, edit, fragment):
    root = _copy(colmap_txt, tmp_path)
    f = root / "sparse" / "0" / name
    line = _text_line(f, record, edit)
    r, dt = _invoke(["ingest", "colmap", str(root), "--out", str(tmp_path / "m")])
    what = "id" if name == "cameras.txt" else "frame"
    _one_line_error(r, f"{f} line {line} ({what} {record}): {fragment}", seconds=dt)


def test_nan_frame_pose_is_reported_against_frames_not_images(colmap_bin, colmap_txt, tmp_path):
    """Since COLMAP 3.12 an image's pose is its frame's: a NaN there names frames.bin|txt."""
    root = _copy(colmap_bin, tmp_path / "b")
    _poke(root / "sparse/0/frames.bin", 8 + 2 * FRAME + 8 + 32, "<d", float("inf"))
    r, _ = _invoke(["ingest", "colmap", str(root), "--out", str(tmp_path / "mb")])
    line = _one_line_error(r, "frames.bin frame 3 (image 3)")
    assert "images.bin" not in line
    root = _copy(colmap_txt, tmp_path / "t")
    n = _text_line(root / "sparse/0/frames.txt", "3", lambda p: p[:6] + ["inf"] + p[7:])
    r, _ = _invoke(["ingest", "colmap", str(root), "--out", str(tmp_path / "mt")])
    assert "images.txt" not in _one_line_error(r, f"frames.txt line {n} (frame 3): rig_from_world pose")


def test_pose_of_the_frame_is_named_after_pycolmap_too(colmap_bin):
    """Past the file checks, a pose check names the frame's record."""
    import pycolmap

    from fpgs_flow.data.colmap import _pose_where

    model = colmap_bin / "sparse" / "0"
    im = pycolmap.Reconstruction(str(model)).images[2]
    assert _pose_where(model, im) == f"{model / 'frames.bin'} frame {im.frame_id} (image 2, im1.png)"


# ---------------------------------------------------------------------------- nerfstudio, KITTI-360


@pytest.mark.parametrize(("key", "value", "fragment"), [
    ("fl_x", -5.0, "focal length fl_x is -5"), ("fl_y", 0.0, "focal length fl_y is 0"),
    ("cx", -1.0, "principal point cx is -1"), ("w", 0, "image w is 0"), ("h", -6, "image h is -6")])
def test_nerfstudio_intrinsics_must_be_positive(tmp_path, key, value, fragment):
    import cv2

    root = tmp_path / "ns"
    root.mkdir()
    cv2.imwrite(str(root / "a.png"), np.zeros((6, 8, 3), np.uint8))
    meta = {"fl_x": 5.0, "fl_y": 5.0, "cx": 4.0, "cy": 3.0, "w": 8, "h": 6, "camera_model": "PINHOLE",
            "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}
    meta[key] = value
    (root / "transforms.json").write_text(json.dumps(meta))
    r, dt = _invoke(["ingest", "nerfstudio", str(root), "--out", str(tmp_path / "m")])
    _one_line_error(r, f"{root / 'transforms.json'} frames[0] (a.png): {fragment}", seconds=dt)


def _kitti_calibration(root: Path, p_rect: str, s_rect: str) -> Path:
    calib = root / "calibration"
    calib.mkdir(parents=True)
    rect = "R_rect_{c}: 1 0 0 0 1 0 0 0 1\n"
    good_p, good_s = "P_rect_01: 60 0 80 -30 0 60 24 0 0 0 1 0\n", "S_rect_01: 160 48\n"
    (calib / "perspective.txt").write_text(f"calib_time: 09-Jan-2015 00:00:00\n{s_rect}{rect.format(c='00')}{p_rect}"
                                           f"{good_s}{rect.format(c='01')}{good_p}")
    pose = "1 0 0 0 0 1 0 0 0 0 1 0"
    (calib / "calib_cam_to_pose.txt").write_text(f"image_00: {pose}\nimage_01: {pose}\n")
    return calib / "perspective.txt"


@pytest.mark.parametrize(("p_rect", "s_rect", "fragment"), [
    ("P_rect_00: -60 0 80 0 0 60 24 0 0 0 1 0\n", "S_rect_00: 160 48\n", "line 4 (P_rect_00): focal length fx is -60"),
    ("P_rect_00: 60 0 80 0 0 60 -24 0 0 0 1 0\n", "S_rect_00: 160 48\n", "line 4 (P_rect_00): principal point cy is -24"),
    ("P_rect_00: 60 0 80 0 0 60 24 0 0 0 1 0\n", "S_rect_00: 0 48\n", "line 2 (S_rect_00): image width is 0")])
def test_kitti360_perspective_intrinsics_must_be_positive(tmp_path, p_rect, s_rect, fragment):
    persp = _kitti_calibration(tmp_path / "kitti", p_rect, s_rect)
    r, dt = _invoke(["ingest", "kitti360", str(tmp_path / "kitti"), "--sequence", "2013_05_28_drive_0000_sync",
                     "--out", str(tmp_path / "m")])
    _one_line_error(r, f"{persp} {fragment}", seconds=dt)
