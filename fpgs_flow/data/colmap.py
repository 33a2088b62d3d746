"""COLMAP reader (text or binary models through pycolmap) into a manifest.

ROOT holds ``images/`` and a model in ``sparse/0/`` (or directly ``sparse/``).
Camera models PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV and
FULL_OPENCV are read; the distorted ones are undistorted to pinhole by
default (``undistort="opencv"``, see :mod:`fpgs_flow.data.undistort`) into a
cache folder that mirrors the dataset layout and becomes the manifest root
(``dataset.json`` then says ``undistorted: true`` and keeps ``source_root``).
``undistort="carry"`` keeps the distortion instead (``camera_model =
"OPENCV"``, ``distortion`` in OpenCV's order: ``[k1, k2, p1, p2]``, or the 8
rational coefficients of FULL_OPENCV) for a distortion-aware renderer.
Fisheye and other models are refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError
from fpgs_flow.imagefiles import IMAGE_SUFFIXES

from .common import DEPTH_DIRS, SEMANTIC_DIRS, camera_columns, check_rigid, check_size, find_sidecar, split_for
from .colmap_model import check_model_files, pose_source
from .manifest import IngestResult, require_finite_rows
from .readers import DatasetReader, ReadContext, UndistortOptions, dataset_root, has_images, option, register_reader, tree
from .undistort import Undistorter, check_undistort_mode, unsupported_model

SUPPORTED_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def find_model_dir(root: Path) -> Path:
    for cand in (root / "sparse" / "0", root / "sparse"):
        if any((cand / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return cand
    raise FileNotFoundError(f"{root}: no COLMAP model found (looked for sparse/0/cameras.bin|txt and sparse/cameras.bin|txt)")


def camera_params(model: str, params: np.ndarray, where: str, advice: str | None = None) -> tuple[float, float, float, float, list[float]]:
    """(fx, fy, cx, cy, OpenCV coefficients: [k1, k2, p1, p2], FULL_OPENCV's
    [k1, k2, p1, p2, k3, k4, k5, k6], or [] for a pinhole) of a COLMAP camera."""
    p = [float(x) for x in params]
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3], []
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2], []
    if model == "SIMPLE_RADIAL":
        return p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0]
    if model == "RADIAL":
        return p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0]
    if model == "OPENCV":
        return p[0], p[1], p[2], p[3], p[4:8]
    if model == "FULL_OPENCV":  # the same rational model and order as OpenCV's 8 coefficients
        return p[0], p[1], p[2], p[3], p[4:12]
    raise unsupported_model(where, model, SUPPORTED_MODELS, *([advice] if advice else []))


def _text_line_of(model_dir: Path, table: str, item_id: int) -> str:
    """'<table>.txt line N' of the row of ``item_id`` (its first field) in a
    text model; '<table>.bin' with the id in a binary one."""
    f = model_dir / f"{table}.txt"
    if not f.is_file():
        return f"{model_dir / table}.bin id {item_id}"
    with open(f) as fh:
        for n, line in enumerate(fh, 1):
            if line.startswith("#") or not line.strip():
                continue
            if line.split()[0] == str(item_id):
                return f"{f} line {n} (id {item_id})"
    return str(f)


def _pose_where(model_dir: Path, im) -> str:  # type: ignore[no-untyped-def]
    """The record that holds an image's pose: its frame's (COLMAP 3.12 on:
    ``frames.bin|txt``, rig_from_world) or its own line in ``images``."""
    text = (model_dir / "cameras.txt").is_file()
    if pose_source(model_dir) == "frames":
        if text:
            return f"{_text_line_of(model_dir, 'frames', im.frame_id)} (image {im.image_id}, {im.name})"
        return f"{model_dir / 'frames.bin'} frame {im.frame_id} (image {im.image_id}, {im.name})"
    if text:
        return _text_line_of(model_dir, "images", im.image_id)
    return f"{model_dir / 'images.bin'} image {im.image_id} ({im.name})"


def _model_files(model_dir: Path) -> str:
    ext = ".txt" if (model_dir / "cameras.txt").is_file() else ".bin"
    return str(model_dir / f"cameras{ext}")


def read_colmap(root: str | Path, options: ColmapOptions, ctx: ReadContext) -> IngestResult:
    import pycolmap

    root = dataset_root(root)
    images_dir, test_every, undistort, cache_dir = options.images_dir, options.test_every, options.undistort, options.cache_dir
    check_undistort_mode(undistort)
    model_dir = find_model_dir(root)
    # sizes, counts and values first, naming the file: pycolmap trusts a binary
    # file's counts (a truncated one allocates until bad_alloc) and names no line
    check_model_files(model_dir)
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain RuntimeErrors with C++ text
        raise UserInputError(f"{model_dir}: cannot read COLMAP model: {str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__}") from None
    report, checker = ctx.progress, ctx.checker
    cams: dict[int, tuple] = {}
    for cid, cam in rec.cameras.items():
        where = f"{_model_files(model_dir)} camera {cid}"
        advice = f"undistort the images first with COLMAP (colmap image_undistorter --image_path {root / images_dir} --input_path {model_dir} --output_path OUT) and ingest OUT"
        cams[cid] = (cam.model_name, int(cam.width), int(cam.height)) + camera_params(cam.model_name, cam.params, where, advice)

    images = sorted(rec.images.values(), key=lambda im: im.name)
    skipped = {"no_pose": 0}
    posed = []
    for im in images:
        if not im.has_pose:
            skipped["no_pose"] += 1
            continue
        posed.append(im)
    # Images on disk that the model does not pose are skipped and counted.
    img_root = root / images_dir
    if not img_root.is_dir():
        raise FileNotFoundError(f"{img_root}: images folder not found")
    named = {im.name for im in images}
    on_disk = [p for p in img_root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES]
    skipped["no_pose"] += sum(1 for p in on_disk if p.relative_to(img_root).as_posix() not in named)

    undist_root = None
    if undistort == "opencv" and any(any(cams[im.camera_id][7]) for im in posed):
        undist_root = Path(cache_dir) if cache_dir is not None else root / ".fpgs_undistorted"
        undist_root = undist_root.resolve()
    undistorter = Undistorter(root, undist_root) if undist_root is not None else None

    frames = []
    sequence = model_dir.name if model_dir.parent.name == "sparse" else "0"
    try:
        for i, im in enumerate(posed):
            model_name, w, h, fx, fy, cx, cy, dist = cams[im.camera_id]
            dist = list(dist) if any(dist) else []  # all-zero coefficients: a pinhole camera
            rel = f"{images_dir}/{im.name}"
            listed = f"{model_dir}/images (image {im.image_id})"
            size = checker.size(root / rel, listed)
            check_size(root / rel, size, (w, h), f"{_model_files(model_dir)} camera {im.camera_id}")
            w2c = np.vstack([im.cam_from_world().matrix(), [0.0, 0.0, 0.0, 1.0]])
            w2c = check_rigid(w2c, _pose_where(model_dir, im))
            c2w = np.linalg.inv(w2c)
            c2w[3] = (0.0, 0.0, 0.0, 1.0)
            sem = find_sidecar(root, rel, SEMANTIC_DIRS, (".png",))
            dep = find_sidecar(root, rel, DEPTH_DIRS, (".npy", ".png", ".exr"))
            row = {
                "frame_id": im.name,
                "sequence": sequence,
                "camera": str(im.camera_id),
                "frame_index": i,
                "timestamp": None,
                "image_path": rel,
                **camera_columns(w, h, fx, fy, cx, cy, dist, c2w),
                "split": split_for(i, test_every),
                "semantic_path": sem,
                "depth_path": dep,
            }
            if undistorter is not None:
                row = undistorter.frame(row, f"{_model_files(model_dir)} camera {im.camera_id} ({model_name})")
            frames.append(row)
            report((i + 1) / max(1, len(posed)), f"checked {im.name}")
    finally:
        if undistorter is not None:
            undistorter.save()  # keep what was undistorted, even when a later file failed

    points = None
    if rec.num_points3D():
        ids = sorted(rec.points3D.keys())
        xyz = np.array([rec.points3D[k].xyz for k in ids], dtype=np.float64).reshape(-1, 3)
        require_finite_rows((xyz,), lambda i: _text_line_of(model_dir, "points3D", ids[i]), "3D point")
        rgb = np.array([rec.points3D[k].color for k in ids], dtype=np.uint8).reshape(-1, 3)
        points = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "r": rgb[:, 0], "g": rgb[:, 1], "b": rgb[:, 2], "sequence": [sequence] * len(ids)}
    return IngestResult(
        reader="colmap",
        root=undist_root if undist_root is not None else root,
        source_root=root if undist_root is not None else None,
        frames=frames,
        sequences=[sequence],
        points=points,
        undistorted=undist_root is not None,
        skipped=skipped,
        extra={"model_dir": str(model_dir), "test_every": test_every, **({"undistorted_files": undistorter.stats()} if undistorter is not None else {})},
    )


class ColmapOptions(UndistortOptions):
    test_every: int = option(8, "Every N-th image (sorted by name) is a test image; 0 = none.", ge=0, le=1_000_000)
    images_dir: str = option("images", "Image folder under ROOT.", flag="--images")


@register_reader
class ColmapReader(DatasetReader):
    name = "colmap"
    summary = "COLMAP model (text or binary) + images."
    layout = "sparse/"
    root_help = "Dataset root holding images/ and sparse/0/ (or sparse/)."
    options = ColmapOptions

    def detect(self, root: Path) -> bool:
        return (root / "sparse").is_dir()

    def read(self, root: Path, options: ColmapOptions, ctx: ReadContext) -> IngestResult:
        return read_colmap(root, options, ctx)

    def files(self, root: Path, options: ColmapOptions) -> list[Path]:
        dirs = ("sparse", options.images_dir, *SEMANTIC_DIRS, *DEPTH_DIRS)
        return [f for d in dirs for f in tree(root / d)]

    def has_label_maps(self, root: Path, sequences: list[str]) -> bool:
        return any(has_images(root / d) for d in SEMANTIC_DIRS)
