"""Dataset images read as a camera sees them: the pixels a render of that
camera is compared with (training, registration checks)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .camera import Camera


def load_image(path: Path, camera: Camera, distortion: Sequence[float] | None, scale: float) -> np.ndarray:
    """RGB float32 [0, 1] image, undistorted (OpenCV k1 k2 p1 p2) and resized
    to ``camera`` (already scaled)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if distortion is not None and any(abs(float(d)) > 0 for d in distortion):
        k = np.array([[camera.fx / scale, 0, camera.cx / scale], [0, camera.fy / scale, camera.cy / scale], [0, 0, 1]])
        img = cv2.undistort(img, k, np.asarray(list(distortion), dtype=np.float64))
    if (img.shape[1], img.shape[0]) != (camera.width, camera.height):
        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return img.astype(np.float32) / 255.0
