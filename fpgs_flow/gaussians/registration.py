"""Registration check of an imported scene: does it line up with the
dataset's cameras?

A few training views spread over the capture are rendered and compared with
their images. The criterion is chosen for the method, not for one sample:

- The scene must beat the best *blank* render, the flat image of each view's
  own mean colour (the closest any constant image gets, so at least as close
  as a render of any background), by ``min_gain_db`` (default 0.5 dB) of the
  PSNR pooled over the views. Why it separates: a render that does not line
  up with the image is uncorrelated with it, and then its error is
  ``var(image) + var(render) + (mean difference)^2 >= var(image)``, the flat
  image's error, so it cannot win; a scene trained on these images explains
  part of their variance. Measured on the tiny synthetic city (80x60,
  textured; its sky and ground make the flat image look good: 18.4 dB),
  the hard case: a scene trained 300 iterations gains about +2.6 dB, 100
  iterations +1.1, the blurry depth-splatted scene of the tests +1.6; the
  300-iteration scene rotated 90 degrees about the vertical -0.3, scaled 2x
  -2.3, and the test scene in a nerfstudio-like normalised frame -9.4 (it
  renders mostly background). (A well-trained scene of a real capture is
  expected far above the margin: 25-30 dB against a flat 10-15 dB; not
  measured here.) The small positive margin keeps a chance correlation of a
  few views (the horizon, the sky at the top) from passing.
- Optionally an absolute floor ``min_psnr`` (off by default: PSNR levels
  depend on the capture; the margin does not).

The likely cause named on refusal compares the size of the scene (median
distance of the Gaussians from their median) with that of the dataset's SfM
points (or its cameras): a ratio beyond 3x means the scale is wrong, else
the frame (rotated or shifted).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError

#: a scene this many times bigger or smaller than the reference is "wrong scale"
SCALE_TOLERANCE = 3.0


@dataclass
class RegistrationResult:
    """The rendered views and the verdict."""

    frames: list[str]
    psnr: list[float]  # per view, the scene's render
    flat_psnr: list[float]  # per view, the view's mean colour
    pooled_psnr: float
    pooled_flat_psnr: float
    min_gain_db: float
    min_psnr: float | None
    #: scene size / reference size (SfM points, else cameras); None when unknown
    scale_ratio: float | None
    reference: str  # what the scale was compared with

    @property
    def gain_db(self) -> float:
        return self.pooled_psnr - self.pooled_flat_psnr

    @property
    def ok(self) -> bool:
        return self.gain_db >= self.min_gain_db and (self.min_psnr is None or self.pooled_psnr >= self.min_psnr)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready facts (no paths)."""
        return {"frames": self.frames, "psnr": [round(v, 3) for v in self.psnr],
                "flat_psnr": [round(v, 3) for v in self.flat_psnr], "pooled_psnr": round(self.pooled_psnr, 3),
                "pooled_flat_psnr": round(self.pooled_flat_psnr, 3), "gain_db": round(self.gain_db, 3),
                "min_gain_db": self.min_gain_db, "min_psnr": self.min_psnr, "ok": self.ok,
                "scale_ratio": None if self.scale_ratio is None else round(self.scale_ratio, 4),
                "scale_reference": self.reference}


def _psnr(mse: float) -> float:
    return float(-10.0 * np.log10(max(mse, 1e-10)))


def select_views(rows: Sequence[dict[str, Any]], count: int) -> list[dict[str, Any]]:
    """``count`` rows evenly spread over the capture (sequence, camera, frame order)."""
    ordered = sorted(rows, key=lambda r: (str(r.get("sequence")), str(r.get("camera")), r.get("frame_index") or 0,
                                          str(r.get("frame_id"))))
    if count <= 0 or not ordered:
        return []
    picks = np.unique(np.round(np.linspace(0, len(ordered) - 1, min(count, len(ordered)))).astype(int))
    return [ordered[i] for i in picks]


def robust_size(xyz: np.ndarray, max_points: int = 200_000) -> float:
    """Median distance of points from their median (a subsample of big sets)."""
    pts = np.asarray(xyz, np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    if len(pts) < 2:
        return 0.0
    return float(np.median(np.linalg.norm(pts - np.median(pts, axis=0), axis=1)))


def check_registration(gaussians: Any, manifest: Any, views: int = 4, *, min_gain_db: float = 0.5,
                       min_psnr: float | None = None, background: Sequence[float] = (0.0, 0.0, 0.0),
                       max_side: int = 320, backend: str = "auto") -> RegistrationResult:
    """Render ``views`` training views of ``manifest`` (a loaded
    :class:`~fpgs_flow.data.manifest.Manifest`) with ``gaussians`` (a
    :class:`~fpgs_flow.gaussians.tensors.GaussianTensors`) and compare them
    with the images, at most ``max_side`` pixels on the longer side."""
    import torch

    from .images import load_image

    from .camera import Camera
    from .render import render

    rows = manifest.frame_rows("train") or manifest.frame_rows()
    chosen = select_views(rows, views)
    if not chosen:
        raise UserInputError(f"{manifest.path}: no frames to check the scene's registration against")
    psnr, flat, mses, flat_mses = [], [], [], []
    # a 4D scene's instances are box-local (no boxes here): the static part tells whether it lines up
    ids = getattr(gaussians, "instance_ids", None)
    hide_instances = {} if ids is not None and bool((ids >= 0).any()) else None
    for r in chosen:
        cam = Camera.from_row(r)
        scale = min(1.0, max_side / max(cam.width, cam.height))
        if scale < 1.0:
            cam = cam.scaled(scale)
        image = torch.from_numpy(load_image(manifest.image_file(r), cam, r.get("distortion"), scale))
        with torch.no_grad():
            out = render(gaussians, cam, background=tuple(background), backend=backend,
                         instance_transforms=hide_instances).rgb.clamp(0, 1).cpu()
        mse = float(((out.double() - image.double()) ** 2).mean())
        flat_mse = float(image.double().reshape(-1, 3).var(dim=0, unbiased=False).mean())
        mses.append(mse)
        flat_mses.append(flat_mse)
        psnr.append(_psnr(mse))
        flat.append(_psnr(flat_mse))
    ratio, reference = _scale_ratio(gaussians, manifest)
    return RegistrationResult(frames=[str(r["frame_id"]) for r in chosen], psnr=psnr, flat_psnr=flat,
                              pooled_psnr=_psnr(float(np.mean(mses))), pooled_flat_psnr=_psnr(float(np.mean(flat_mses))),
                              min_gain_db=float(min_gain_db), min_psnr=min_psnr, scale_ratio=ratio, reference=reference)


def _scale_ratio(gaussians: Any, manifest: Any) -> tuple[float | None, str]:
    points = manifest.points_xyz_rgb()
    if points is not None and len(points[0]) >= 10:
        ref, what = robust_size(points[0]), "SfM points"
    else:
        ref, what = robust_size(manifest.cam_to_world()[:, :3, 3]), "cameras"
    size = robust_size(gaussians.means.detach().cpu().numpy())
    if ref <= 0 or size <= 0:
        return None, what
    return size / ref, what


def likely_cause(result: RegistrationResult, fmt: str, has_transforms: bool) -> str:
    """What probably went wrong, for the one-line refusal."""
    r = result.scale_ratio
    if r is not None and not 1 / SCALE_TOLERANCE <= r <= SCALE_TOLERANCE:
        what = f"wrong scale (the scene is {1 / r:.0f}x smaller than the {result.reference})" if r < 1 else \
            f"wrong scale (the scene is {r:.0f}x larger than the {result.reference})"
    else:
        what = "wrong frame (the scene is rotated or shifted relative to the cameras)"
    if fmt == "nerfstudio" and not has_transforms:
        hint = "a nerfstudio export in its normalised frame: give its dataparser_transforms.json"
    elif fmt == "nerfstudio":
        hint = ("check that the dataparser_transforms.json belongs to this export (a dataset ingested from COLMAP "
                "also needs transforms.json's applied_transform)")
    else:  # a nerfstudio export imported as another format lands in its normalised frame, misfit the same way
        hint = ("was the scene trained on these images, in this dataset's frame? If it is a nerfstudio export, "
                "give format nerfstudio and its dataparser_transforms.json")
    return f"{what}; {hint}"


def refusal(result: RegistrationResult, name: str, fmt: str, has_transforms: bool) -> str:
    """The one line that refuses a mis-registered scene."""
    floor = f" and the floor {result.min_psnr:.1f} dB" if result.min_psnr is not None else ""
    return (f"{name} does not line up with the dataset's cameras: PSNR {result.pooled_psnr:.1f} dB over "
            f"{len(result.frames)} training views, not {result.min_gain_db:g} dB above their flat mean colour's "
            f"{result.pooled_flat_psnr:.1f} dB{floor}; likely {likely_cause(result, fmt, has_transforms)}")
