"""Distorted cameras made pinhole at ingest, with OpenCV.

Every renderer of the pipeline is pinhole, so the COLMAP and nerfstudio
readers undistort by default: images bilinearly, label and depth maps by
nearest neighbour (label ids and depths are never blended), into a cache
folder that mirrors the dataset layout and becomes the manifest's root.

The new intrinsics keep the image size and the pixel aspect ratio (one
scale for fx and fy) and are the widest view in which every output pixel
comes from inside the source image (OpenCV's ``alpha = 0``, computed here
with converged point undistortion): no black border, which the photometric
loss would otherwise learn as scene content, and no stretched pixels.

Coordinates: the manifest's intrinsics put pixel centres at +0.5 (COLMAP);
OpenCV's remap puts them at integers, so cx and cy are shifted by 0.5 on the
way in and out. Files already in the cache are reused when their source file
(size, mtime, inode, ctime) and the camera are unchanged.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError

#: recipe of the cached files; bump when the remap changes so old files are redone
RECIPE = 1
INDEX_FILE = "undistort_cache.json"
MAPS_KEPT = 4  # cameras whose remap tables stay in memory (2 float32 images each)
#: what to do with a camera that cannot be made pinhole here
COLMAP_ADVICE = ("undistort the images first with COLMAP (colmap image_undistorter --image_path IMAGES "
                 "--input_path MODEL --output_path OUT) and ingest OUT")
_KEYS = (("image_path", "linear"), ("semantic_path", "nearest"), ("depth_path", "nearest"))


def unsupported_model(where: str, model: str, supported: tuple[str, ...], advice: str = COLMAP_ADVICE) -> UserInputError:
    """The one-line refusal of a camera model that cannot be undistorted to pinhole."""
    return UserInputError(f"{where}: camera model {model} is not supported: the ingest cannot undistort it to a pinhole "
                          f"camera (it reads {', '.join(supported)}); {advice}")


#: ``undistort=`` of the readers whose cameras may be distorted
UNDISTORT_MODES = ("opencv", "carry")


def check_undistort_mode(mode: str) -> str:
    """``mode`` when it is one of :data:`UNDISTORT_MODES`; the one message otherwise."""
    if mode not in UNDISTORT_MODES:
        raise UserInputError(f"undistort must be 'opencv' (undistort to pinhole, the default) or 'carry' (keep the "
                             f"distortion), got {mode!r}")
    return mode


def _criteria() -> tuple[int, int, float]:
    import cv2

    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def undistort_points(pts: np.ndarray, k: np.ndarray, dist: np.ndarray, p: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) distorted pixels -> undistorted pixels of ``p`` (normalised
    coordinates when ``p`` is None), iterated to convergence (OpenCV's plain
    call stops after 5 iterations, short of it towards strong corners)."""
    import cv2

    src = np.asarray(pts, np.float64).reshape(-1, 1, 2)
    p = np.eye(3) if p is None else np.asarray(p, np.float64)  # identity: normalised coordinates
    it = getattr(cv2, "undistortPointsIter", None)  # OpenCV 4; OpenCV 5 takes the criteria directly
    if it is not None:
        out = it(src, k, dist, R=np.eye(3), P=p, criteria=_criteria())
    else:
        out = cv2.undistortPoints(src, k, dist, R=np.eye(3), P=p, criteria=_criteria())
    return out.reshape(-1, 2)


def _opencv_k(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """A camera matrix in OpenCV pixel coordinates from manifest intrinsics (centres at +0.5)."""
    return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


def pinhole_for(fx: float, fy: float, cx: float, cy: float, dist: list[float], size: tuple[int, int], where: str) -> tuple[float, float, float, float]:
    """New pinhole (fx, fy, cx, cy), manifest convention, for a distorted
    camera: same size and aspect, every output pixel inside the source."""
    import cv2

    w, h = size
    k, d = _opencv_k(fx, fy, cx, cy), np.asarray(dist, np.float64)
    # the border's extremes lie near the principal point's row and column: sample them exactly
    xs = np.sort(np.append(np.linspace(0.0, w - 1.0, 128), np.clip(k[0, 2], 0.0, w - 1.0)))
    ys = np.sort(np.append(np.linspace(0.0, h - 1.0, 128), np.clip(k[1, 2], 0.0, h - 1.0)))
    n = len(xs)
    sides = [np.stack([np.zeros(n), ys], 1), np.stack([np.full(n, w - 1.0), ys], 1),
             np.stack([xs, np.zeros(n)], 1), np.stack([xs, np.full(n, h - 1.0)], 1)]
    border = np.concatenate(sides)
    und = undistort_points(border, k, d)
    back = cv2.projectPoints(np.concatenate([und, np.ones((len(und), 1))], 1), np.zeros(3), np.zeros(3), k, d)[0].reshape(-1, 2)
    err = float(np.abs(back - border).max()) if np.all(np.isfinite(back)) else float("inf")
    left, right, top, bottom = (und[i * n:(i + 1) * n] for i in range(4))
    x0, x1, y0, y1 = left[:, 0].max(), right[:, 0].min(), top[:, 1].max(), bottom[:, 1].min()
    if not err < 1e-3 or not (x0 < x1 and y0 < y1):
        raise UserInputError(f"{where}: distortion {list(map(float, dist))} cannot be inverted over the image "
                             f"(round trip {err:.3g} px at the border); check the calibration, or {COLMAP_ADVICE}")
    scale = max((w - 1.0) / (x1 - x0) / fx, (h - 1.0) / (y1 - y0) / fy)
    nfx, nfy = fx * scale, fy * scale
    ncx = (w - 1.0) / 2.0 - nfx * (x0 + x1) / 2.0
    ncy = (h - 1.0) / 2.0 - nfy * (y0 + y1) / 2.0
    return float(nfx), float(nfy), float(ncx + 0.5), float(ncy + 0.5)


def _safe_rel(rel: str) -> str:
    """A cache path for a dataset path; one that leaves the root (absolute,
    or with '..') is put under ``_outside/`` so nothing is written beside the dataset."""
    p = Path(rel)
    if not p.is_absolute() and ".." not in p.parts:
        return p.as_posix()
    return Path("_outside", *[s for s in p.parts if s not in ("..", p.anchor)]).as_posix()


def _fingerprint(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]


class Undistorter:
    """Undistorts frame rows from ``src_root`` into ``dst_root``; maps are
    computed once per camera, files already there and still valid reused."""

    def __init__(self, src_root: Path, dst_root: Path) -> None:
        self.src, self.dst = Path(src_root), Path(dst_root)
        self.index_file = self.dst / INDEX_FILE
        try:
            data = json.loads(self.index_file.read_text())
            self.index: dict[str, Any] = data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            self.index = {}
        self._cameras: dict[tuple, tuple[tuple[float, float, float, float], tuple[np.ndarray, np.ndarray]]] = {}
        self.written = 0
        self.reused = 0

    def _camera(self, row: dict, where: str):
        key = (row["fx"], row["fy"], row["cx"], row["cy"], tuple(row["distortion"]), row["width"], row["height"])
        if key not in self._cameras:
            import cv2

            size = (row["width"], row["height"])
            new = pinhole_for(row["fx"], row["fy"], row["cx"], row["cy"], row["distortion"], size, where)
            maps = cv2.initUndistortRectifyMap(_opencv_k(*key[:4]), np.asarray(key[4], np.float64), None, _opencv_k(*new), size, cv2.CV_32FC1)
            if len(self._cameras) >= MAPS_KEPT:  # a model with one camera per image: bound the memory
                self._cameras.pop(next(iter(self._cameras)))
            self._cameras[key] = (new, maps)
        return self._cameras[key]

    def frame(self, row: dict, where: str) -> dict:
        """The row with its files in the cache and, when it was distorted,
        pinhole intrinsics; ``where`` names the camera in errors."""
        out = dict(row)
        cam = self._camera(row, where) if row["distortion"] else None
        for key, interp in _KEYS:
            if not row.get(key):
                continue
            rel = _safe_rel(row[key])
            src, dst = (Path(row[key]) if Path(row[key]).is_absolute() else self.src / row[key]), self.dst / rel
            out[key] = rel
            if cam is None:
                self._link(src, dst, rel)
                continue
            sig = [RECIPE, interp, *_fingerprint(src), list(cam[0]), [row["fx"], row["fy"], row["cx"], row["cy"]], list(row["distortion"])]
            if dst.is_file() and self.index.get(rel) == sig:
                self.reused += 1
                continue
            _remap_file(src, dst, cam[1], interp)
            self.index[rel] = sig
            self.written += 1
        if cam is not None:
            fx, fy, cx, cy = cam[0]
            out.update(camera_model="PINHOLE", distortion=[], fx=fx, fy=fy, cx=cx, cy=cy)
        return out

    def _link(self, src: Path, dst: Path, rel: str) -> None:
        """A file of an undistorted camera: hard link (copy across devices),
        kept while it is the same file as the source."""
        if dst.is_file() and dst.stat().st_ino == src.stat().st_ino:
            self.reused += 1
            return
        sig = ["copy", *_fingerprint(src)]
        if dst.is_file() and self.index.get(rel) == sig:
            self.reused += 1
            return
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.unlink(missing_ok=True)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
            self.index[rel] = sig
        self.written += 1

    def save(self) -> None:
        if not self.written:
            return  # nothing new: leave the index (and its mtime) as it is
        self.dst.mkdir(parents=True, exist_ok=True)
        tmp = self.index_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.index))
        os.replace(tmp, self.index_file)

    def stats(self) -> dict[str, int]:
        return {"written": self.written, "reused": self.reused}


def _remap_file(src: Path, dst: Path, maps: tuple[np.ndarray, np.ndarray], interp: str) -> None:
    import cv2

    mode = cv2.INTER_LINEAR if interp == "linear" else cv2.INTER_NEAREST
    # replicate, not black: float round-off at the edge must not blend in a border colour
    remap = lambda a: cv2.remap(a, maps[0], maps[1], mode, borderMode=cv2.BORDER_REPLICATE)  # noqa: E731
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.part{dst.suffix}")
    if src.suffix.lower() == ".npy":
        try:
            arr = np.load(src)
        except (OSError, ValueError) as e:
            raise UserInputError(f"{src}: cannot read depth map ({e})") from None
        with open(tmp, "wb") as f:
            np.save(f, remap(arr))
    else:
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UserInputError(f"{src}: image is unreadable or corrupt")
        if not cv2.imwrite(str(tmp), remap(img)):
            raise OSError(f"{tmp}: cannot write undistorted image")
    os.replace(tmp, dst)
