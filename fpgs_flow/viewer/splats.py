"""Kept Gaussians -> what viser's splat renderer takes (centres, 3x3
covariances, RGB, opacity), static and, for a 4D scene, the moving
instances placed at a frame by :func:`fpgs_flow.dynamic.scene.world_gaussians_at`.

viser draws each splat in one colour: the degree-0 SH term
(``SH_C0 * sh_dc + 0.5``), which is what fpgs-flow's renderer gives at
``sh_degree=0``; higher SH bands (view-dependent colour) are not sent.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from fpgs_flow.gaussians.layout import SH_C0

from .budget import SplatRows


@dataclass
class SplatArrays:
    """The arguments of ``viser.SceneApi.add_gaussian_splats``."""

    centers: np.ndarray  # (N, 3) float32
    covariances: np.ndarray  # (N, 3, 3) float32
    rgbs: np.ndarray  # (N, 3) float32 in [0, 1]
    opacities: np.ndarray  # (N, 1) float32 in [0, 1]

    @property
    def n(self) -> int:
        return int(len(self.centers))


def covariances(quats: np.ndarray, log_scales: np.ndarray) -> np.ndarray:
    """R diag(exp(2 log_scales)) R^T of wxyz quaternions (normalised here)."""
    q = quats.astype(np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q.T
    r = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)
    # viser sends covariances as float16 (max 65504): no entry exceeds the
    # largest squared scale, so scales are capped at 250 scene units
    rs = r * np.exp(np.minimum(log_scales.astype(np.float64), np.log(250.0)))[:, None, :]
    return (rs @ rs.transpose(0, 2, 1)).astype(np.float32)


def rgb_of(sh_dc: np.ndarray) -> np.ndarray:
    """Degree-0 colour, clamped to [0, 1] as an 8-bit buffer will be."""
    return np.clip(SH_C0 * sh_dc.astype(np.float32) + 0.5, 0.0, 1.0)


def opacity_of(logits: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-logits.astype(np.float64)))).astype(np.float32)[:, None]


def static_splats(rows: SplatRows, sh_dc: np.ndarray | None = None) -> SplatArrays:
    """The static Gaussians (``instance_id < 0``) of ``rows``; ``sh_dc``: the
    colours of a stylised store at the same rows, instead of the scene's."""
    mask = rows.instance_id < 0
    dc = rows.sh_dc if sh_dc is None else sh_dc
    return SplatArrays(rows.means[mask].astype(np.float32), covariances(rows.quats[mask], rows.log_scales[mask]),
                       rgb_of(dc[mask]), opacity_of(rows.opacity_logits[mask]))


def dynamic_splats(rows: SplatRows, transforms: Mapping[int, np.ndarray], sh_dc: np.ndarray | None = None) -> SplatArrays:
    """The moving instances of ``rows`` placed by ``transforms`` (instance id ->
    4x4 object-to-world at one frame, :meth:`BoxTracks.transforms_at`);
    instances without a box at that frame are left out, as the renderer hides them."""
    import torch

    from fpgs_flow.dynamic.scene import world_gaussians_at
    from fpgs_flow.gaussians.tensors import GaussianTensors

    mask = rows.instance_id >= 0
    dc = (rows.sh_dc if sh_dc is None else sh_dc)[mask]
    if not mask.any():
        return _empty()
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    g = GaussianTensors(t(rows.means[mask]), t(rows.quats[mask]), t(rows.log_scales[mask]),
                        t(rows.opacity_logits[mask]), t(dc)[:, None, :],
                        instance_ids=torch.as_tensor(rows.instance_id[mask].astype(np.int64)))
    placed = world_gaussians_at(g, transforms)
    if placed.n == 0:
        return _empty()
    return SplatArrays(placed.means.numpy().astype(np.float32),
                       covariances(placed.quats.numpy(), placed.log_scales.numpy()),
                       rgb_of(placed.sh[:, 0, :].numpy()), opacity_of(placed.opacity_logits.numpy()))


def _empty() -> SplatArrays:
    return SplatArrays(np.zeros((0, 3), np.float32), np.zeros((0, 3, 3), np.float32),
                       np.zeros((0, 3), np.float32), np.zeros((0, 1), np.float32))
