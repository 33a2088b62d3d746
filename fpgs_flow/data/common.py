"""Checks and helpers shared by the dataset readers."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError
from fpgs_flow.recorded_paths import relative_path

SEMANTIC_DIRS = ("semantics", "semantic")
DEPTH_DIRS = ("depths", "depth")


def read_json(path: Path) -> Any:
    """The JSON in ``path``; a missing file or bad JSON is one line naming the file (and line)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserInputError(f"{path} line {e.lineno}: invalid JSON ({e.msg})") from None


def check_rigid(m: np.ndarray, where: str, tol: float = 1e-5) -> np.ndarray:
    """Return ``m`` as a 4x4 float64 rigid transform, or raise ValueError
    naming ``where`` (file, line) when it has NaNs or a non-rotation block."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise UserInputError(f"{where}: expected a 3x4 or 4x4 pose, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise UserInputError(f"{where}: pose contains NaN or infinite values")
    r = m[:3, :3]
    err = np.abs(r @ r.T - np.eye(3)).max()
    if err > tol or abs(np.linalg.det(r) - 1.0) > tol:
        raise UserInputError(f"{where}: pose rotation is not orthonormal (|R R^T - I| = {err:.2e}, det = {np.linalg.det(r):.4f})")
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        raise UserInputError(f"{where}: last pose row is {m[3].tolist()}, expected [0, 0, 0, 1]")
    return m


#: the largest image side accepted (pixels): a negative size written into an
#: unsigned 64-bit field (COLMAP's cameras.bin) reads as about 1.8e19
MAX_IMAGE_SIDE = 1 << 20


def check_intrinsics(where: str, sizes: dict[str, float], focals: dict[str, float], centres: dict[str, float]) -> None:
    """Refuse an image size, focal length or principal point that is not a
    finite number above 0 (a negative focal length mirrors every view, a zero
    one divides by 0), naming ``where`` and the field as the file names it."""
    for field, value in sizes.items():
        if not (1 <= value <= MAX_IMAGE_SIDE):  # False for NaN too
            raise UserInputError(f"{where}: image {field} is {value:g}; it must be a whole number from 1 to {MAX_IMAGE_SIDE}")
    for kind, values in (("focal length", focals), ("principal point", centres)):
        for field, value in values.items():
            if not (0 < value < float("inf")):
                raise UserInputError(f"{where}: {kind} {field} is {value:g}; it must be a finite number above 0")


def camera_columns(width: int, height: int, fx: float, fy: float, cx: float, cy: float, distortion: list[float],
                   cam_to_world: np.ndarray) -> dict[str, Any]:
    """The camera columns of a frames.parquet row, in the schema's order: the
    model is OPENCV when there are distortion coefficients, else PINHOLE."""
    return {
        "width": width,
        "height": height,
        "camera_model": "OPENCV" if distortion else "PINHOLE",
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "distortion": list(distortion),
        "cam_to_world": cam_to_world.reshape(-1).tolist(),
    }


def split_for(index: int, test_every: int) -> str:
    """LLFF/3DGS rule: every ``test_every``-th frame (index % n == 0) is a
    test frame; ``test_every <= 0`` puts every frame in train."""
    return "test" if test_every > 0 and index % test_every == 0 else "train"


def find_sidecar(root: Path, rel_image: str, dirs: tuple[str, ...], exts: tuple[str, ...]) -> str | None:
    """A label/depth file with the same stem as the image under one of
    ``dirs`` at the dataset root, as a path relative to ``root``."""
    stem = Path(rel_image).with_suffix("")
    # images/<sub>/<stem> -> <dir>/<sub>/<stem>
    parts = stem.parts[1:] if len(stem.parts) > 1 else stem.parts
    for d in dirs:
        for ext in exts:
            rel = Path(d, *parts).with_suffix(ext)
            if (root / rel).is_file():
                return rel.as_posix()
    return None


class ImageChecker:
    """Decodes images once to check they exist, are readable and have the
    expected size; remembers (size, mtime, inode, ctime) fingerprints in a
    JSON cache so a re-run only re-reads the files that changed (an edit
    whose mtime was put back with ``touch -r`` still changes the ctime)."""

    def __init__(self, cache_file: Path | None = None) -> None:
        self.cache_file = cache_file
        self.cache: dict[str, list] = {}
        if cache_file is not None and cache_file.is_file():
            try:
                data = json.loads(cache_file.read_text())
                self.cache = data if isinstance(data, dict) else {}
            except (OSError, json.JSONDecodeError):
                self.cache = {}
        self.decoded = 0
        self.reused = 0

    def size(self, path: Path, listed_in: str) -> tuple[int, int]:
        """(width, height) of an image file; raises FileNotFoundError /
        ValueError naming the file and where it was listed."""
        try:
            st = path.stat()
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: image not found (listed in {listed_in})") from None
        # relative to the cache's folder: the ingest artifact holding it records no absolute path
        key = relative_path(path, self.cache_file.parent) if self.cache_file is not None else str(path.resolve())
        fp = [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]
        hit = self.cache.get(key)
        # [*fp, w, h]; entries of another shape (older caches kept [size, mtime, w, h]) are decoded again
        if isinstance(hit, list) and len(hit) == len(fp) + 2 and hit[: len(fp)] == fp:
            self.reused += 1
            return int(hit[-2]), int(hit[-1])
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UserInputError(f"{path}: image is unreadable or corrupt (listed in {listed_in})")
        self.decoded += 1
        h, w = img.shape[:2]
        self.cache[key] = fp + [w, h]
        return w, h

    def save(self) -> None:
        if self.cache_file is None:
            return
        self.cache_file.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.cache_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.cache))
        os.replace(tmp, self.cache_file)


def check_size(path: Path, got: tuple[int, int], want: tuple[int, int], source: str) -> None:
    if tuple(got) != tuple(want):
        raise UserInputError(f"{path}: image is {got[0]}x{got[1]} but {source} says {want[0]}x{want[1]}")


def parse_frame_range(text: str | None) -> tuple[int | None, int | None]:
    """'START:END' (END inclusive, either side may be empty) -> (start, end)."""
    if text is None or text == "":
        return None, None
    if ":" not in text:
        raise UserInputError(f"frame range {text!r} must look like START:END (e.g. 100:250)")
    a, b = text.split(":", 1)
    try:
        start = int(a) if a.strip() else None
        end = int(b) if b.strip() else None
    except ValueError:
        raise UserInputError(f"frame range {text!r}: START and END must be integers") from None
    if start is not None and end is not None and end < start:
        raise UserInputError(f"frame range {text!r}: END is before START")
    return start, end


def checked_frame_range(text: str | None) -> str | None:
    """``text`` when it is a frame range (for the validators of every ``frames`` knob)."""
    parse_frame_range(text)
    return text


def camera_names(v: Any) -> Any:
    """Camera names as a manifest or the command line give them ("00,01",
    [0, 1], ["00"]), numeric ones zero-padded to two digits as KITTI-360 names
    its image_0X folders; anything else is left for the field's type to refuse."""
    items = v.split(",") if isinstance(v, str) else v
    if not isinstance(items, (list, tuple)):
        return v
    names = [str(c).strip() for c in items if str(c).strip()]
    return [c.zfill(2) if c.isdigit() else c for c in names]
