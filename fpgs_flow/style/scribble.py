"""Scribble stylisation (FPGS appendix A).

The user paints colours over a rendered view of the scene. The view's
rendered semantic features (latents decoded by the scene's autoencoder) are
clustered; each cluster's key is its mean feature, and its style code is the
mean and std of the scribble image's VGG features over the same pixels. That
dictionary then stylises the whole scene through the usual semantic matching
and local AdaIN, so the scribbled colours reach every Gaussian that matches
the scribbled regions, in every view.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fpgs_flow.errors import UserInputError

from .dictionary import StyleDictionary, build_image_dictionary

LatentDecoder = Callable[[Tensor], Tensor]


def render_view_features(gaussians, camera, ae_decode: LatentDecoder, alpha_min: float = 0.5):
    """RGB (H,W,3 uint8), decoded semantic features (H,W,D) and the mask of
    pixels the scene covers, for one camera."""
    from fpgs_flow.gaussians.render import render

    if gaussians.latents is None:
        raise UserInputError("the scene has no semantic latents (run the lift stage first)")
    with torch.no_grad():
        r = render(gaussians, camera, features=gaussians.latents)
        lat = r.features / r.alpha.clamp_min(1e-6)[..., None]  # un-premultiply: a latent, not a blend with black
        h, w, c = lat.shape
        feats = ae_decode(lat.reshape(-1, c)).reshape(h, w, -1)
    rgb = (r.rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    return rgb, feats.numpy().astype(np.float32), (r.alpha.numpy() >= alpha_min)


def scribble_dictionary(
    scribble: np.ndarray,
    view_features: np.ndarray,
    mask: np.ndarray,
    style_encoder: Callable[[Tensor], Tensor],
    *,
    clusters: int = 10,
    local_weight: float = 1.0,
    seed: int = 0,
) -> tuple[StyleDictionary, np.ndarray]:
    """Dictionary {rendered cluster key: scribble style code over that cluster}.

    ``scribble`` (H,W,3 uint8) is the painted view, ``view_features`` its
    rendered semantic features (H,W,D). Pixels outside ``mask`` (empty sky,
    background) are given the nearest covered pixel's features so that they
    do not form clusters of their own."""
    if scribble.shape[:2] != view_features.shape[:2]:
        raise UserInputError(f"the scribble is {scribble.shape[1]}x{scribble.shape[0]} but the view renders "
                         f"{view_features.shape[1]}x{view_features.shape[0]}: paint over the written view")
    if not mask.any():
        raise UserInputError("the chosen view shows none of the scene")
    feats = view_features.copy()
    if not mask.all():
        import cv2

        # index of the nearest covered pixel for every uncovered one
        _, labels = cv2.distanceTransformWithLabels((~mask).astype(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(mask)
        lut = np.zeros(labels.max() + 1, np.int64)
        lut[labels[ys, xs]] = np.arange(len(ys))
        near = lut[labels]
        feats[~mask] = view_features[ys[near[~mask]], xs[near[~mask]]]
    d, cmap, _ = build_image_dictionary(
        scribble, lambda image, label_map: feats, style_encoder, clusters=clusters,
        local_weight=local_weight, seed=seed, source="scribble",
    )
    return d, cmap


def load_camera(manifest: str | Path, view: str):
    """The camera of frame ``view`` (a frame_id, or an index into the frames)."""
    import pyarrow.parquet as pq

    from fpgs_flow.gaussians.camera import Camera

    path = Path(manifest)
    path = path / "frames.parquet" if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"{path}: manifest frames.parquet not found")
    rows = pq.read_table(path).to_pylist()
    for r in rows:
        if str(r["frame_id"]) == view:
            return Camera.from_row(r)
    if view.isdigit() and int(view) < len(rows):
        return Camera.from_row(rows[int(view)])
    raise UserInputError(f"{path}: no frame {view!r} (frame ids look like {rows[0]['frame_id']!r})")
