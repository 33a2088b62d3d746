"""The lifting benchmark's ground truth: adaptive surfels and the class of reconstructed Gaussians."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from fpgs_flow.semantics.features import FrameRecord
from support.script_modules import load_script

SKY = 23


def _bench():
    return load_script("benchmarks/bench_lifting.py")


def _frame(tmp_path, w=48, h=32):
    """A camera at the origin looking down +z at the plane z = 5: label 11 left, 7 right, top 6 rows sky."""
    (tmp_path / "images").mkdir()
    (tmp_path / "semantics").mkdir()
    (tmp_path / "depths").mkdir()
    depth = np.full((h, w), 5.0, np.float32)
    lab = np.full((h, w), 11, np.uint8)
    lab[:, w // 2 + 3 :] = 7
    depth[:6] = 0
    lab[:6] = SKY
    np.save(tmp_path / "depths" / "f.npy", depth)
    cv2.imwrite(str(tmp_path / "semantics" / "f.png"), lab)
    cv2.imwrite(str(tmp_path / "images" / "f.png"), np.full((h, w, 3), 128, np.uint8))
    row = {"frame_id": "f", "split": "train", "width": w, "height": h, "fx": 40.0, "fy": 40.0, "cx": w / 2,
           "cy": h / 2, "cam_to_world": np.eye(4).ravel().tolist(), "depth_path": "depths/f.npy"}
    return FrameRecord(row=row, image_path=tmp_path / "images" / "f.png", semantic_path=tmp_path / "semantics" / "f.png"), lab


def test_adaptive_surfels_never_straddle_a_class_boundary(tmp_path):
    bench = _bench()
    fr, lab = _frame(tmp_path)
    g, labels, boundary, spacing = bench.adaptive_surfels([fr], levels=(8, 4, 2), scale=0.5)
    assert g.n > 0 and not boundary.any()
    assert set(np.unique(spacing)) <= {8, 4, 2} and (spacing == 8).any() and (spacing == 2).any()
    means = g.means.double().numpy()
    assert np.allclose(means[:, 2], 5.0, atol=1e-4)  # on the plane, none on the sky
    u = np.floor(40 * means[:, 0] / means[:, 2] + 24).astype(int)
    v = np.floor(40 * means[:, 1] / means[:, 2] + 16).astype(int)
    assert np.all(lab[v, u] == labels)
    # +-2 sigma of every disc (sigma = 0.5 x spacing, flat in the plane) has one label
    for ui, vi, s, c in zip(u, v, spacing, labels):
        win = lab[max(vi - s, 0) : vi + s + 1, max(ui - s, 0) : ui + s + 1]
        assert np.all(win == c)
    sc = torch.exp(g.log_scales).numpy()
    assert np.allclose(sc[:, 1], 0.5 * spacing * 5 / 40, rtol=1e-4) and np.all(sc[:, 2] < 0.2 * sc[:, 1])
    # without strict mode the finest level fills the boundary band, flagged as boundary discs
    g2, labels2, boundary2, _ = bench.adaptive_surfels([fr], levels=(8, 4, 2, 1), strict=False)
    assert g2.n > g.n and boundary2.any()


def test_truth_from_ground_truth(tmp_path):
    bench = _bench()
    fr, _ = _frame(tmp_path)
    means = np.array([
        [-1.0, 0.5, 5.0],   # on the plane, left: 11
        [1.5, 0.5, 5.02],   # on the plane within 3 %, right: 7
        [-1.0, 0.5, 4.0],   # 20 % in front of the surface: no truth
        [0.0, -15.0, 50.0],  # projects onto the sky: sky
        [0.0, 0.0, -5.0],   # behind the camera: no truth
    ])
    tr = bench.truth_from_ground_truth(means, [fr], SKY, rel_tol=0.03)
    assert tr["label"].tolist() == [11, 7, -1, SKY, -1]
    assert tr["votes"].tolist() == [1, 1, 0, 0, 0]
    assert tr["sky"].tolist() == [False, False, False, True, False]
