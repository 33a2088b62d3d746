"""Scenes trained elsewhere: INRIA / gsplat / nerfstudio .ply files into a
Gaussian store in the dataset's frame, streamed in chunks.

- ``inria`` and ``gsplat``: the standard 3DGS layout (:mod:`.ply` reads it by
  property name: any order, with or without ``nx ny nz``, SH degree 0..3,
  other properties ignored). gsplat's exporter writes the same layout without
  normals, so both are the same reader.
- ``nerfstudio``: a splatfacto export. nerfstudio trains in its own frame:
  the dataparser orients, centres and scales the poses of transforms.json
  (``x_ns = scale * (T x + t)``, saved as ``dataparser_transforms.json``:
  ``transform`` 3x4 and ``scale``). Mapping back is
  ``x_data = inverse(T) . (x_ns / scale)``: log-scales shift by
  ``-log(scale)``, rotations compose with ``T``'s rotation inverse, and SH of
  degree >= 1 are rotated by the same rotation (:mod:`.sh_rotation`).
  Without a transforms file the .ply is taken as already in the dataset frame
  (nerfstudio's world-frame export); the registration check then tells.

The frame reached is the one of transforms.json, which is what the
``nerfstudio`` reader ingests. For COLMAP data, ``ns-process-data`` also
wrote an ``applied_transform`` (an axis swap / flip) into transforms.json:
the COLMAP frame is ``inverse(applied)`` of it, so importing into a dataset
ingested from the COLMAP model needs that file too (``applied=``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

from .layout import DEFAULT_CHUNK_ROWS
from .sh_rotation import rotate_sh_rest
from .store import GaussianStore

FORMATS = ("inria", "gsplat", "nerfstudio")


@dataclass(frozen=True)
class Similarity:
    """``x' = scale * rotation @ x + translation``; ``rotation`` orthogonal
    (a reflection is allowed: covariances and SH follow it exactly)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    @property
    def rotates(self) -> bool:
        return not np.allclose(self.rotation, np.eye(3), atol=1e-12)

    def apply(self, chunk: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The chunk's Gaussians moved by this similarity (a new dict)."""
        r = np.asarray(self.rotation, np.float64)
        out = dict(chunk)
        means = chunk["means"].astype(np.float64)
        out["means"] = (self.scale * means @ r.T + self.translation).astype(np.float32)
        out["log_scales"] = (chunk["log_scales"].astype(np.float64) + np.log(self.scale)).astype(np.float32)
        # a reflection M acts on covariances like the rotation -M (M S M^T = (-M) S (-M)^T)
        proper = r if np.linalg.det(r) > 0 else -r
        out["quats"] = quat_multiply(rotation_to_quat(proper), chunk["quats"].astype(np.float64)).astype(np.float32)
        if chunk["sh_rest"].shape[1] and self.rotates:
            out["sh_rest"] = rotate_sh_rest(chunk["sh_rest"], r)
        return out


def rotation_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion w, x, y, z of a proper rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(r, np.float64)).as_quat()
    return np.array([w, x, y, z])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of w, x, y, z quaternions (``a`` (4,) or (N, 4),
    ``b`` (N, 4)): the rotation b, then a. The norm of ``b`` is kept."""
    aw, ax, ay, az = np.moveaxis(np.broadcast_to(a, b.shape), -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"transforms file not found: {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise UserInputError(f"{path}: expected a JSON object")
    return data


def _homogeneous(value: object, path: Path, name: str) -> np.ndarray:
    """A 3x4 (or 4x4) rigid transform as 4x4 float64."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(m)):
        raise UserInputError(f"{path}: field '{name}' must be a 3x4 matrix of numbers (got shape {m.shape})")
    out = np.eye(4)
    out[: m.shape[0]] = m
    if not np.allclose(out[3], [0, 0, 0, 1]) or not np.allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-5):
        raise UserInputError(f"{path}: field '{name}' is not a rotation and translation")
    return out


def read_dataparser_transforms(path: str | Path) -> tuple[np.ndarray, float]:
    """(4x4 ``transform``, ``scale``) of a nerfstudio dataparser_transforms.json."""
    p = Path(path)
    data = _read_json(p)
    if "transform" not in data or "scale" not in data:
        raise UserInputError(f"{p}: not a dataparser_transforms.json (needs 'transform' and 'scale')")
    scale = data["scale"]
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
        raise UserInputError(f"{p}: field 'scale' must be a number above 0, got {scale!r}")
    return _homogeneous(data["transform"], p, "transform"), float(scale)


def read_applied_transform(path: str | Path) -> np.ndarray:
    """4x4 ``applied_transform`` of a nerfstudio transforms.json."""
    p = Path(path)
    data = _read_json(p)
    if "applied_transform" not in data:
        raise UserInputError(f"{p}: has no 'applied_transform' (give the transforms.json ns-process-data wrote)")
    return _homogeneous(data["applied_transform"], p, "applied_transform")


def nerfstudio_to_dataset(transforms: str | Path, applied: str | Path | None = None) -> Similarity:
    """The similarity from nerfstudio's training frame to the dataset's:
    ``x_data = inverse(applied) . inverse(T) . (x_ns / scale)``."""
    t, scale = read_dataparser_transforms(transforms)
    g = np.linalg.inv(t)
    if applied is not None:
        g = np.linalg.inv(read_applied_transform(applied)) @ g
    return Similarity(rotation=g[:3, :3], translation=g[:3, 3], scale=1.0 / scale)


@dataclass
class ImportResult:
    """What :func:`import_scene` wrote."""

    store: GaussianStore
    format: str
    n: int
    sh_degree: int
    #: whether view-dependent colour (SH degree >= 1) was rotated into the dataset frame
    sh_rotated: bool
    frame: Similarity | None
    warnings: list[str] = field(default_factory=list)
    #: a 4D scene (an ``instance_id`` property): its instance ids >= 0; None: a static scene
    instance_ids: list[int] | None = None


def import_scene(ply: str | Path, out: str | Path, fmt: str = "inria", transforms: str | Path | None = None,
                 applied: str | Path | None = None, rows: int = DEFAULT_CHUNK_ROWS,
                 chunk_rows: int = DEFAULT_CHUNK_ROWS) -> ImportResult:
    """Import a .ply trained elsewhere into a new store at ``out`` in the
    dataset's frame (see the module docstring)."""
    if fmt not in FORMATS:
        raise UserInputError(f"unknown scene format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt != "nerfstudio" and (transforms is not None or applied is not None):
        raise UserInputError(f"a transforms file applies to nerfstudio exports only, not to format {fmt!r}")
    if applied is not None and transforms is None:
        raise UserInputError("an applied_transform needs the dataparser_transforms.json too")
    frame = nerfstudio_to_dataset(transforms, applied) if transforms is not None else None
    warnings = []
    if fmt == "nerfstudio" and frame is None:
        warnings.append(f"{Path(ply).name}: no dataparser_transforms.json given; taking the nerfstudio export "
                        "as already in the dataset frame (if it is in nerfstudio's normalised frame, give its "
                        "dataparser_transforms.json)")
    mapper: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None if frame is None else frame.apply
    from .ply import import_ply

    store = import_ply(ply, out, rows=rows, chunk_rows=chunk_rows, transform=mapper)
    instances = store.attrs.get("instance_ids")
    if instances is not None and frame is not None:  # the boxes are in the dataset frame, not nerfstudio's
        raise UserInputError(f"{Path(ply).name}: a 4D scene (instance_id) must be in the dataset frame; "
                             "export it without nerfstudio's normalisation and give no transforms file")
    rotated = frame is not None and frame.rotates and store.sh_degree >= 1
    store.update_attrs(imported={"format": fmt, "sh_rotated": rotated,
                                 "transforms": None if transforms is None else Path(transforms).name})
    return ImportResult(store=store, format=fmt, n=store.n, sh_degree=store.sh_degree, sh_rotated=rotated,
                        frame=frame, warnings=warnings, instance_ids=instances)
