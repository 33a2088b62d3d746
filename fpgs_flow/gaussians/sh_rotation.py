"""Rotating real spherical-harmonic colour coefficients (degree 1..3, the
3DGS basis of :mod:`fpgs_flow.gaussians.render.sh`) with the scene.

When a scene is rotated by ``R`` (``x' = R x``), a Gaussian's colour seen
along the new direction ``d'`` must be its old colour along ``R^T d'``. Each
degree ``l`` spans a space that rotations map onto itself, so there is one
(2l+1) x (2l+1) matrix ``M_l`` with ``Y_l(R^T d) = Y_l(d) M_l`` for every
direction; the new coefficients are ``c'_l = M_l c_l``. ``M_l`` is found by
least squares from the basis evaluated at a fixed set of well-spread
directions (more than 2l+1 of them, so the fit is exact to rounding): no
Wigner-D sign conventions to get wrong, and any orthogonal matrix works
(a reflection too). Degree 0 is rotation invariant.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .layout import num_sh_rest

#: directions the per-degree maps are fitted on (16 per coefficient of degree 3)
_N_DIRECTIONS = 112


@lru_cache(maxsize=1)
def _directions() -> np.ndarray:
    """A Fibonacci sphere: well spread, deterministic, (N, 3) float64."""
    i = np.arange(_N_DIRECTIONS) + 0.5
    z = 1.0 - 2.0 * i / _N_DIRECTIONS
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """The renderer's own SH basis (float64), so both always agree."""
    import torch

    from .render.sh import sh_basis

    return sh_basis(torch.from_numpy(np.ascontiguousarray(dirs, np.float64)), degree).numpy()


def _check_rotation(rotation: np.ndarray) -> np.ndarray:
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation must be a finite 3x3 matrix, got shape {r.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
        raise ValueError("rotation is not orthogonal (a scale or shear cannot rotate SH coefficients)")
    return r


def sh_rotation_matrices(rotation: np.ndarray, degree: int) -> list[np.ndarray]:
    """``[M_1, ..., M_degree]``: the (2l+1)-square maps of each degree for
    ``rotation`` (see the module docstring)."""
    r = _check_rotation(rotation)
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    return [m.copy() for m in _fitted_maps(r.tobytes(), degree)]


@lru_cache(maxsize=16)
def _fitted_maps(rotation_bytes: bytes, degree: int) -> tuple[np.ndarray, ...]:
    """The fit of :func:`sh_rotation_matrices`, once per rotation: an import
    rotates every chunk of a scene by the same matrix."""
    r = np.frombuffer(rotation_bytes, np.float64).reshape(3, 3)
    dirs = _directions()
    basis = _basis(dirs, degree)
    rotated = _basis(dirs @ r, degree)  # row i: Y(R^T d_i)
    out = []
    for l in range(1, degree + 1):
        block = slice(l * l, (l + 1) ** 2)
        m, *_ = np.linalg.lstsq(basis[:, block], rotated[:, block], rcond=None)
        out.append(m)
    return tuple(out)


def rotate_sh_rest(sh_rest: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Rotate ``sh_rest`` (N, K, C) — coefficients 1..K of every channel, K
    = (degree+1)^2 - 1 — by ``rotation``; returns a new float32 array."""
    rest = np.asarray(sh_rest)
    k = rest.shape[1]
    degree = {num_sh_rest(d): d for d in range(4)}.get(k)
    if rest.ndim != 3 or degree is None:
        raise ValueError(f"sh_rest must be (N, K, C) with K in 0, 3, 8, 15; got shape {rest.shape}")
    out = np.empty(rest.shape, np.float32)
    for l, m in enumerate(sh_rotation_matrices(rotation, degree), start=1):
        block = slice(l * l - 1, (l + 1) ** 2 - 1)  # sh_rest has no DC row
        out[:, block] = np.einsum("ij,njc->nic", m, rest[:, block].astype(np.float64))
    return out
