"""Writing a synthetic dataset to disk: sparse points with real tracks as a
COLMAP model (through pycolmap), and rendered views as PNG / NPY files."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from fpgs_flow.errors import UserInputError

from fpgs_flow.data import labels as L
from .views import RenderedView, TrueCamera

Spec = TypeVar("Spec")
Progress = Callable[[float, str], None]


def start_dataset(out_dir: str | Path, size: str, sizes: Mapping[str, Spec], what: str,
                  progress: Progress | None) -> tuple[Spec, Path, Progress]:
    """(the spec of ``size``, the output folder, created, and the progress
    callback or a silent one) for a generator of ``what`` ("city", "drive");
    an unknown size is one line naming the choices."""
    if size not in sizes:
        raise UserInputError(f"unknown {what} size {size!r}; choose one of {', '.join(sizes)}")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    return sizes[size], root, progress or (lambda f, m: None)


# --------------------------------------------------------------------------
# Sparse points with real tracks.

@dataclass
class Tracks:
    """Sparse points and their observations, sorted by (point, camera)."""

    xyz: np.ndarray  # (P,3)
    rgb: np.ndarray  # (P,3) uint8
    point: np.ndarray  # (K,) observation -> point index
    camera: np.ndarray  # (K,) observation -> camera index
    uv: np.ndarray  # (K,2) exact projection, COLMAP pixel convention

    @property
    def lengths(self) -> np.ndarray:
        return np.bincount(self.point, minlength=len(self.xyz))


def sample_tracks(
    cameras: list[TrueCamera], depths: list[np.ndarray], images: list[np.ndarray], labels: list[np.ndarray], n_per_image: int, seed: int
) -> Tracks:
    """Surface points back-projected from random pixels, with every camera
    that sees them (depth test against its depth map) and their exact 2D
    projections; points seen by fewer than two cameras are dropped."""
    rng = np.random.default_rng(seed + 3000)
    xyz_all, rgb_all = [], []
    for cam, dep, img, lab in zip(cameras, depths, images, labels):
        ok = np.flatnonzero((dep.reshape(-1) > 0) & (lab.reshape(-1) != L.SKY))
        if len(ok) == 0:
            continue
        pick = rng.choice(ok, size=min(n_per_image, len(ok)), replace=False)
        v, u = np.divmod(pick, cam.width)
        z = dep.reshape(-1)[pick].astype(np.float64)
        xc = np.stack([(u + 0.5 - cam.cx) / cam.fx * z, (v + 0.5 - cam.cy) / cam.fy * z, z], axis=1)
        xyz_all.append(xc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3])
        rgb_all.append(img.reshape(-1, 3)[pick])
    xyz = np.concatenate(xyz_all)
    rgb = np.concatenate(rgb_all)
    pts, cams_, uvs = [], [], []
    for ci, (cam, dep) in enumerate(zip(cameras, depths)):
        w2c = cam.world_to_cam
        pc = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        zc = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = cam.fx * pc[:, 0] / zc + cam.cx
            y = cam.fy * pc[:, 1] / zc + cam.cy
        idx = np.flatnonzero((zc > 0.1) & (x >= 0) & (y >= 0) & (x < cam.width) & (y < cam.height))
        dz = dep[np.floor(y[idx]).astype(int), np.floor(x[idx]).astype(int)]
        vis = idx[(dz > 0) & (np.abs(dz - zc[idx]) < 0.01 * zc[idx] + 0.03)]
        pts.append(vis)
        cams_.append(np.full(len(vis), ci))
        uvs.append(np.stack([x[vis], y[vis]], axis=1))
    point = np.concatenate(pts)
    camera = np.concatenate(cams_)
    uv = np.concatenate(uvs)
    counts = np.bincount(point, minlength=len(xyz))
    keep = counts >= 2
    remap = np.cumsum(keep) - 1
    sel = keep[point]
    point, camera, uv = remap[point[sel]], camera[sel], uv[sel]
    order = np.lexsort((camera, point))
    return Tracks(xyz[keep], rgb[keep], point[order], camera[order], uv[order])


def write_colmap_model(model_dir: Path, cameras: list[TrueCamera], tracks: Tracks, model_format: str = "bin") -> None:
    """Write cameras (one PINHOLE camera per distinct intrinsics), posed images
    with their 2D observations and points3D with tracks through pycolmap."""
    import pycolmap

    if model_format not in ("bin", "txt"):
        raise UserInputError(f"model_format must be 'bin' or 'txt', got {model_format!r}")
    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for cam in cameras:
        key = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(
                pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height, params=[cam.fx, cam.fy, cam.cx, cam.cy], camera_id=cam_ids[key])
            )
    # Index of each observation among its image's keypoints (stable order).
    by_cam = np.argsort(tracks.camera, kind="stable")
    first = np.searchsorted(tracks.camera[by_cam], np.arange(len(cameras)))
    kp_index = np.empty(len(tracks.camera), dtype=np.int64)
    kp_index[by_cam] = np.arange(len(by_cam)) - first[tracks.camera[by_cam]]
    last = np.append(first[1:], len(by_cam))
    for ci, cam in enumerate(cameras):
        key = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
        kp = tracks.uv[by_cam[first[ci] : last[ci]]]
        img = pycolmap.Image(name=cam.name, keypoints=np.ascontiguousarray(kp, np.float64).reshape(-1, 2), camera_id=cam_ids[key], image_id=ci + 1)
        w2c = cam.world_to_cam
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3]))
    starts = np.searchsorted(tracks.point, np.arange(len(tracks.xyz) + 1))
    for p in range(len(tracks.xyz)):
        sl = slice(starts[p], starts[p + 1])
        track = pycolmap.Track([pycolmap.TrackElement(int(c) + 1, int(k)) for c, k in zip(tracks.camera[sl], kp_index[sl])])
        rec.add_point3D(tracks.xyz[p], track, tracks.rgb[p])
    model_dir.mkdir(parents=True, exist_ok=True)
    if model_format == "bin":
        rec.write_binary(str(model_dir))
    else:
        rec.write_text(str(model_dir))


# --------------------------------------------------------------------------
# Image files.

def write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    arr = img[..., ::-1] if img.ndim == 3 else img
    # encoded in memory, written by Python: a failed write is an OSError with its errno (a full disk
    # says so, naming the file), where cv2.imwrite only returns False after libpng prints to stderr
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise ValueError(f"{path}: cannot encode an image of shape {img.shape} as PNG")
    from fpgs_flow.os_failures import writing

    with writing(path), open(path, "wb") as f:
        f.write(buf.tobytes())


def write_view(root: Path, rel_image: str, rel_semantic: str | None, view: RenderedView, rel_depth: str | None = None) -> None:
    write_png(root / rel_image, view.rgb)
    if rel_semantic:
        write_png(root / rel_semantic, view.label)
    if rel_depth:
        (root / rel_depth).parent.mkdir(parents=True, exist_ok=True)
        np.save(root / rel_depth, view.depth)
