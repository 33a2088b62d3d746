"""box_mask: the pixels of a projected 3D box, also for a box partly behind
the camera (a car alongside or just passed), which is cut at the near plane
rather than shrunk to its corners in front."""

from __future__ import annotations

import numpy as np

from fpgs_flow.dynamic.metrics import box_mask
from fpgs_flow.gaussians.camera import Camera


def _box(center, size):
    m = np.diag([*size, 1.0])
    m[:3, 3] = center
    return m


def test_a_box_in_front_covers_its_projection_only():
    cam = Camera.look_at([0, 0, 0], [0, 0, 1], width=80, height=60, fov_x_deg=60)
    mask = box_mask(cam, {1: _box([0, 0, 5], [1, 1, 1])})
    assert 0.01 < mask.mean() < 0.2 and mask[30, 40]


def test_a_box_around_the_camera_covers_the_whole_image():
    cam = Camera.look_at([0, 0, 0], [0, 0, 1], width=80, height=60, fov_x_deg=60)
    mask = box_mask(cam, {1: _box([0, 0, 0.5], [0.6, 0.6, 2])})  # from behind the camera to 1.5 m ahead
    assert mask.mean() > 0.99  # the corners in front alone project to a third of the width


def test_a_car_alongside_reaches_the_image_edge():
    cam = Camera.look_at([0, 0, 0], [0, 0, 1], width=80, height=60, fov_x_deg=90)
    # 2.5 m long, its rear 1 m behind the camera, 1.5 m to the right: its near side fills the image's right edge
    mask = box_mask(cam, {1: _box([1.5, 0, 0.25], [1.8, 1.5, 2.5])})
    cols = np.flatnonzero(mask.any(axis=0))
    assert cols.min() > 45 and mask[:, 79].all()  # its far end alone covers rows 10 to 50


def test_a_pose_that_is_not_finite_covers_nothing():
    cam = Camera.look_at([0, 0, 0], [0, 0, 1], width=80, height=60, fov_x_deg=60)
    bad = _box([0, 0, 5], [1, 1, 1])
    bad[0, 3] = np.nan
    assert not box_mask(cam, {1: bad}).any()
