"""A top-down picture of the blocks: cores (filled), expanded regions
(outlines), points (grey) and cameras (dots, coloured by their core block)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .partition import BlockLayout

PALETTE = np.array([
    [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [170, 110, 40],
], np.uint8)


def draw_blocks(layout: BlockLayout, cam_xyz: np.ndarray, points: np.ndarray | None, path: Path, size: int = 800) -> None:
    cams = layout.frame.to_ground(cam_xyz)[:, :2]
    pts = layout.frame.to_ground(points)[:, :2] if points is not None and len(points) else np.zeros((0, 2))
    ext_lo = np.min([b.expanded_min for b in layout.blocks], axis=0)
    ext_hi = np.max([b.expanded_max for b in layout.blocks], axis=0)
    span = float(np.max(ext_hi - ext_lo)) or 1.0
    pad = 30
    scale = (size - 2 * pad) / span

    def px(uv: np.ndarray) -> np.ndarray:
        q = (np.clip(uv, ext_lo, ext_hi) - ext_lo) * scale + pad
        return np.stack([q[..., 0], size - q[..., 1]], -1).astype(np.int32)  # v up on the picture

    img = np.full((size, size, 3), 255, np.uint8)
    overlay = img.copy()
    for b in layout.blocks:
        col = PALETTE[b.index % len(PALETTE)].tolist()[::-1]  # BGR
        lo, hi = np.maximum(b.core_min, ext_lo), np.minimum(b.core_max, ext_hi)
        cv2.rectangle(overlay, tuple(px(lo)), tuple(px(hi)), col, -1)
    img = cv2.addWeighted(overlay, 0.25, img, 0.75, 0)
    for q in px(pts[:: max(1, len(pts) // 20000)]) if len(pts) else []:
        img[q[1] - 0 : q[1] + 1, q[0] : q[0] + 1] = (150, 150, 150)
    for b in layout.blocks:
        col = PALETTE[b.index % len(PALETTE)].tolist()[::-1]
        cv2.rectangle(img, tuple(px(b.expanded_min)), tuple(px(b.expanded_max)), col, 2)
        centre = px((np.maximum(b.core_min, ext_lo) + np.minimum(b.core_max, ext_hi)) / 2)
        cv2.putText(img, f"{b.block_id} ({len(b.frame_ids)} cams)", (int(centre[0]) - 50, int(centre[1])),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    core_idx = layout.assign_core(cam_xyz)
    for q, k in zip(px(cams), core_idx):
        cv2.circle(img, (int(q[0]), int(q[1])), 3, PALETTE[k % len(PALETTE)].tolist()[::-1], -1)
        cv2.circle(img, (int(q[0]), int(q[1])), 3, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)
