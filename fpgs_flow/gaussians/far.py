"""The far limit of a render: Gaussians wholly beyond ``far`` metres of
camera depth are not drawn (the far plane of a rasteriser; gsplat's
``far_plane``).

gsplat culls by the depth of a Gaussian's centre. Here a Gaussian is beyond
when the near side of its bounding sphere (centre depth minus
:data:`~fpgs_flow.gaussians.spatial.SIGMAS` sigmas of its largest axis, the
sphere the row bounds and the frustum tests use) is past the plane, so a
large Gaussian straddling it is kept whole and the cut never clips a
footprint. The same test serves the store read (:func:`read_view`) and every
render backend (:func:`far_hidden`, which hides by zero opacity, keeping the
rows so that features, colours and per-Gaussian outputs stay aligned), so a
view read from an indexed store and the whole store draw the same set.
Moving instances are tested where their frame's box places them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from fpgs_flow.errors import UserInputError
from fpgs_flow.params import float_field

from .spatial import SIGMAS

if TYPE_CHECKING:
    from .camera import Camera
    from .tensors import GaussianTensors

#: the logit hidden rows get: opacity 1e-13, under every backend's 1/255 cut
HIDDEN_LOGIT = -30.0
#: the renderers' near plane (``render(near=)``), under which no far may be
NEAR = 0.01


class FarOptions(BaseModel):
    """The far limit knob, one definition for the stages that render frames
    (``shared(FarOptions, "far")``)."""

    model_config = ConfigDict(extra="forbid")
    far: float | None = float_field(None, gt=NEAR, description=(
        "far plane in metres of camera depth: Gaussians wholly beyond it are not read or drawn (null: no limit)"))


def check_far(far: float | None, near: float = NEAR, name: str = "far") -> float | None:
    """``far`` as a float (None: no limit); not a finite number above
    ``near`` is a one-line error naming ``name``."""
    if far is None:
        return None
    if isinstance(far, bool) or not isinstance(far, (int, float)) or not math.isfinite(far) or far <= near:
        raise UserInputError(f"{name}: {far!r} must be a number of metres greater than the near plane ({near})")
    return float(far)


def beyond_far(means: np.ndarray, log_scales: np.ndarray, camera: Camera, far: float) -> np.ndarray:
    """(N,) bool: the Gaussians (world coordinates) whose bounding sphere
    lies wholly beyond ``far`` of ``camera``'s depth."""
    row = camera.world_to_cam[2]
    m = np.asarray(means)
    # float64 column by column: half the time of a float64 copy and matmul, the same values
    z = m[:, 0] * row[0]
    z += m[:, 1] * row[1]
    z += m[:, 2] * row[2]
    z += row[3]
    z -= SIGMAS * np.exp(np.asarray(log_scales).max(axis=1).astype(np.float64))
    return z > far


def far_hidden(g: GaussianTensors, camera: Camera, far: float,
               instance_transforms: Mapping[int, Any] | None = None) -> GaussianTensors:
    """``g`` with the Gaussians beyond ``far`` at zero opacity (a new
    opacity tensor; the other tensors shared). Instance rows are tested at
    their place under ``instance_transforms`` (object-to-world 4x4, scale
    baked in: the sphere grows by the matrix's largest singular value);
    rows of instances without a transform are left as they are (the
    renderer hides them). The test is :func:`beyond_far`'s, in numpy, so a
    read that dropped rows by it dropped none that this keeps."""
    import dataclasses

    import torch

    means = g.means.detach().cpu().numpy()
    log_scales = g.log_scales.detach().cpu().numpy()
    hide = beyond_far(means, log_scales, camera, far)
    if instance_transforms is not None and g.instance_ids is not None:
        ids = g.instance_ids.detach().cpu().numpy()
        moving = np.flatnonzero(ids >= 0)
        hide[moving] = False  # kept unless placed beyond
        for inst, m in instance_transforms.items():
            sel = moving[ids[moving] == int(inst)]
            if sel.size == 0:
                continue
            mat = np.asarray(_numpy(m), np.float64).reshape(4, 4)
            placed = means[sel].astype(np.float64) @ mat[:3, :3].T + mat[:3, 3]
            grow = np.log(max(float(np.linalg.norm(mat[:3, :3], 2)), 1e-30))
            hide[sel] = beyond_far(placed, log_scales[sel].astype(np.float64) + grow, camera, far)
    if not hide.any():
        return g
    o = g.opacity_logits
    mask = torch.from_numpy(hide).to(o.device).reshape((-1,) + (1,) * (o.dim() - 1))
    return dataclasses.replace(g, opacity_logits=torch.where(mask, torch.full_like(o, HIDDEN_LOGIT), o))


def _numpy(m: Any) -> np.ndarray:
    """A transform as numpy (a torch tensor may carry gradients)."""
    if hasattr(m, "detach"):
        return m.detach().cpu().numpy()
    return np.asarray(m)


__all__ = ["HIDDEN_LOGIT", "NEAR", "FarOptions", "beyond_far", "check_far", "far_hidden"]
