"""nerfstudio ``transforms.json`` reader into a manifest.

Intrinsics (fl_x, fl_y, cx, cy, w, h, k1, k2, k3, p1, p2) may be global or
per frame; ``camera_model`` OPENCV / PINHOLE (SIMPLE_PINHOLE, SIMPLE_RADIAL and
RADIAL are mapped like the COLMAP reader). Distorted frames are undistorted
to pinhole by default, as in the COLMAP reader (``undistort="carry"`` keeps
the OpenCV coefficients ``[k1, k2, p1, p2(, k3)]``); OPENCV_FISHEYE,
EQUIRECTANGULAR and the other models are refused. ``transform_matrix`` is
camera-to-world in OpenGL axes (+X right, +Y up, +Z back); the manifest's
OpenCV axes are obtained by flipping the camera's Y and Z axes
(``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``). ``applied_transform`` (a
dataparser artefact) is not undone. Frames without a transform are skipped
and counted. Paths are relative to the folder of transforms.json.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from fpgs_flow.errors import UserInputError

from .common import camera_columns, check_intrinsics, check_rigid, check_size, read_json, split_for
from .manifest import IngestResult, require_finite
from .readers import DatasetReader, ReadContext, UndistortOptions, dataset_root, option, register_reader
from .undistort import Undistorter, check_undistort_mode, unsupported_model

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
ADVICE = ("convert the capture to pinhole or OPENCV first (e.g. COLMAP's image_undistorter, "
          "then ns-process-data or the colmap reader on its output)")


def read_nerfstudio(root: str | Path, options: NerfstudioOptions, ctx: ReadContext) -> IngestResult:
    root = dataset_root(root)
    test_every, undistort, cache_dir = options.test_every, options.undistort, options.cache_dir
    check_undistort_mode(undistort)
    tf = root / options.transforms
    meta = read_json(tf)
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise UserInputError(f"{tf}: expected an object with a 'frames' list")
    report, checker = ctx.progress, ctx.checker
    rows = []
    skipped = {"no_pose": 0}
    frames = sorted(meta["frames"], key=lambda fr: str(fr.get("file_path", "")))
    for i, fr in enumerate(frames):
        where = f"{tf} frames[{i}] ({fr.get('file_path', '?')})"

        def get(key: str, default=None):
            v = fr.get(key, meta.get(key, default))
            return default if v is None else v

        if "file_path" not in fr:
            raise UserInputError(f"{where}: missing 'file_path'")
        if fr.get("transform_matrix") is None:
            skipped["no_pose"] += 1
            continue
        model = str(get("camera_model", "OPENCV"))
        if model not in SUPPORTED_MODELS:
            raise unsupported_model(f"{where} camera {fr.get('camera', '0')}", model, SUPPORTED_MODELS, ADVICE)
        try:
            fx = float(get("fl_x", get("fl_y")))
            fy = float(get("fl_y", fx))
            w, h = int(get("w")), int(get("h"))
            cx, cy = float(get("cx", w / 2.0)), float(get("cy", h / 2.0))
        except (TypeError, ValueError):
            raise UserInputError(f"{where}: intrinsics need fl_x (or fl_y), w and h") from None
        dist = _distortion(get, model, where)
        require_finite([fx, fy, cx, cy, *dist], where, "intrinsics")
        check_intrinsics(where, {"w": w, "h": h}, {"fl_x": fx, "fl_y": fy}, {"cx": cx, "cy": cy})
        if fr.get("timestamp") is not None:
            require_finite(float(fr["timestamp"]), where, "timestamp")
        m = np.asarray(fr["transform_matrix"], dtype=np.float64)
        c2w = check_rigid(m, where) @ GL_TO_CV
        rel_path = Path(fr["file_path"])
        img = (root / rel_path) if not rel_path.is_absolute() else rel_path
        size = checker.size(img, where)
        check_size(img, size, (w, h), where)
        rel = img.relative_to(root).as_posix() if img.is_relative_to(root) else str(img)
        depth = fr.get("depth_file_path")
        sem = fr.get("semantic_file_path") or fr.get("semantics_path")
        rows.append(
            {
                "frame_id": rel,
                "sequence": "0",
                "camera": str(fr.get("camera", "0")),
                "frame_index": len(rows),
                "timestamp": float(fr["timestamp"]) if fr.get("timestamp") is not None else None,
                "image_path": rel,
                **camera_columns(w, h, fx, fy, cx, cy, dist, c2w),
                "split": "",
                "semantic_path": sem,
                "depth_path": depth,
            }
        )
        report((i + 1) / len(frames), f"checked {rel}")
    for j, r in enumerate(rows):
        r["split"] = split_for(j, test_every)
    extra: dict = {"test_every": test_every}
    src_root = root
    if undistort == "opencv" and any(r["distortion"] for r in rows):
        dst = Path(cache_dir).resolve() if cache_dir is not None else root / ".fpgs_undistorted"
        undistorter = Undistorter(root, dst)
        try:
            rows = [undistorter.frame(r, f"{tf} camera {r['camera']} ({r['frame_id']})") for r in rows]
        finally:
            undistorter.save()
        root, extra["undistorted_files"] = dst, undistorter.stats()
    undistorted = root != src_root
    return IngestResult(reader="nerfstudio", root=root, source_root=src_root if undistorted else None, frames=rows, sequences=["0"],
                        undistorted=undistorted, skipped=skipped, extra=extra)


def _distortion(get: Callable, model: str, where: str) -> list[float]:
    """OpenCV coefficients of a frame: [k1, k2, p1, p2] (k3 appended when
    set), [] for a pinhole. k4..k6 are refused: nerfstudio's own OPENCV
    camera reads k4 as an r^8 term that OpenCV does not have, while its
    FULL_OPENCV conversion writes the rational denominator there."""
    if model in ("PINHOLE", "SIMPLE_PINHOLE"):
        return []
    try:
        k1, k2, k3, p1, p2 = (float(get(k, 0.0)) for k in ("k1", "k2", "k3", "p1", "p2"))
        extra = {k: float(get(k, 0.0)) for k in ("k4", "k5", "k6")}
    except (TypeError, ValueError):
        raise UserInputError(f"{where}: distortion coefficients k1 k2 k3 k4 p1 p2 must be numbers") from None
    if model == "SIMPLE_RADIAL":
        k2 = k3 = p1 = p2 = 0.0
    elif model == "RADIAL":
        k3 = p1 = p2 = 0.0
    bad = [k for k, v in extra.items() if v != 0.0]
    if bad:
        raise UserInputError(f"{where}: {', '.join(bad)} = {', '.join(str(extra[k]) for k in bad)} cannot be read (nerfstudio gives them "
                             f"no single meaning: an r^8 term or a rational denominator); {ADVICE}")
    dist = [k1, k2, p1, p2] + ([k3] if k3 else [])
    return dist if any(dist) else []


class NerfstudioOptions(UndistortOptions):
    test_every: int = option(8, "Every N-th frame (sorted by file path) is a test frame; 0 = none.", ge=0, le=1_000_000)
    transforms: str = option("transforms.json", "Name of the transforms file.")


def _frames_of(tf: Path) -> list:
    """The frames list of a transforms file; [] when it cannot be read (the ingest reports why)."""
    try:
        frames = json.loads(tf.read_text()).get("frames", [])
    except (OSError, ValueError, AttributeError):
        return []
    return frames if isinstance(frames, list) else []


@register_reader
class NerfstudioReader(DatasetReader):
    name = "nerfstudio"
    summary = "nerfstudio transforms.json capture."
    layout = "transforms.json"
    root_help = "Folder holding transforms.json."
    options = NerfstudioOptions

    def detect(self, root: Path) -> bool:
        return (root / "transforms.json").is_file()

    def read(self, root: Path, options: NerfstudioOptions, ctx: ReadContext) -> IngestResult:
        return read_nerfstudio(root, options, ctx)

    def files(self, root: Path, options: NerfstudioOptions) -> list[Path]:
        tf = root / options.transforms
        if not tf.is_file():
            return []
        listed = [root / fr[key] for fr in _frames_of(tf) if isinstance(fr, dict)
                  for key in ("file_path", "depth_file_path", "semantic_file_path") if isinstance(fr.get(key), str) and fr[key]]
        return [tf] + [p for p in listed if p.is_file()]

    def has_label_maps(self, root: Path, sequences: list[str]) -> bool:
        frames = _frames_of(root / "transforms.json")
        return bool(frames) and all(isinstance(f, dict) and f.get("semantic_file_path") for f in frames)
