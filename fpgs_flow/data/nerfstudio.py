"""nerfstudio ``transforms.json`` reader into a manifest.

Intrinsics (fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2) may be global or per
frame; ``camera_model`` OPENCV / PINHOLE (SIMPLE_PINHOLE, SIMPLE_RADIAL and
RADIAL are mapped like the COLMAP reader). ``transform_matrix`` is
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

from .common import ImageChecker, check_rigid, check_size, split_for
from .manifest import IngestResult, require_finite

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")


def read_nerfstudio(
    root: str | Path,
    *,
    transforms: str = "transforms.json",
    test_every: int = 8,
    checker: ImageChecker | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> IngestResult:
    root = Path(root).resolve()
    tf = root / transforms
    if not tf.is_file():
        raise FileNotFoundError(f"{tf}: not found")
    try:
        meta = json.loads(tf.read_text())
    except json.JSONDecodeError as e:
        raise UserInputError(f"{tf} line {e.lineno}: invalid JSON ({e.msg})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise UserInputError(f"{tf}: expected an object with a 'frames' list")
    report = progress or (lambda f, m: None)
    checker = checker or ImageChecker()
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
            raise UserInputError(f"{where}: camera_model {model} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")
        try:
            fx = float(get("fl_x", get("fl_y")))
            fy = float(get("fl_y", fx))
            w, h = int(get("w")), int(get("h"))
            cx, cy = float(get("cx", w / 2.0)), float(get("cy", h / 2.0))
        except (TypeError, ValueError):
            raise UserInputError(f"{where}: intrinsics need fl_x (or fl_y), w and h") from None
        dist = [float(get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")]
        if model in ("PINHOLE", "SIMPLE_PINHOLE"):
            dist = []
        if dist and not any(dist):
            dist = []
        require_finite([fx, fy, cx, cy, *dist], where, "intrinsics")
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
                "width": w,
                "height": h,
                "camera_model": "OPENCV" if dist else "PINHOLE",
                "fx": fx,
                "fy": fy,
                "cx": cx,
                "cy": cy,
                "distortion": dist,
                "cam_to_world": c2w.reshape(-1).tolist(),
                "split": "",
                "semantic_path": sem,
                "depth_path": depth,
            }
        )
        report((i + 1) / len(frames), f"checked {rel}")
    for j, r in enumerate(rows):
        r["split"] = split_for(j, test_every)
    return IngestResult(reader="nerfstudio", root=root, frames=rows, sequences=["0"], skipped=skipped, extra={"test_every": test_every})
