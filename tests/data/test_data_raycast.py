"""The compiled ray caster against the numpy reference, and basic geometry."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from fpgs_flow.data import labels as L
from fpgs_flow.samples.city import SIZES, build_city_world, city_cameras
from fpgs_flow.samples.palettes import DAY
from fpgs_flow.samples.raycast import intersect
from fpgs_flow.samples.shading import shade
from fpgs_flow.samples.views import camera_rays
from fpgs_flow.samples.world import WALL, WorldBuilder

numba = pytest.importorskip("numba")


def _rays(n, seed=0):
    rng = np.random.default_rng(seed)
    o = np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(0.5, 25, n)])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def test_numba_matches_numpy_reference():
    world = build_city_world(SIZES["tiny"], 0)
    # moving cars are rotated boxes: include some
    world = world.with_boxes([(1.0, 2.0, 0.8)], [(2.1, 0.9, 0.75)], [np.array([[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1.0]])], [1], [L.CAR], [26001], [0])
    o, d = _rays(4000)
    a = intersect(world, o, d, backend="numba")
    b = intersect(world, o, d, backend="numpy")
    np.testing.assert_array_equal(a.kind, b.kind)
    np.testing.assert_array_equal(a.index, b.index)
    fin = np.isfinite(a.t)
    np.testing.assert_allclose(a.t[fin], b.t[fin], rtol=1e-9, atol=1e-9)
    sa = intersect(world, o, d, any_hit=True, backend="numba")
    sb = intersect(world, o, d, any_hit=True, backend="numpy")
    np.testing.assert_array_equal(sa.kind > 0, sb.kind > 0)


def test_shaded_image_same_for_both_backends():
    spec = SIZES["tiny"]
    world = build_city_world(spec, 0)
    cam = city_cameras(spec, 0)[9]
    o, d, _ = camera_rays(cam)
    ra, sa, _ = shade(world, DAY, o, d, backend="numba")
    rb, sb, _ = shade(world, DAY, o, d, backend="numpy")
    np.testing.assert_allclose(ra, rb, atol=1e-9)
    np.testing.assert_array_equal(sa.label, sb.label)


def test_box_and_ground_distances():
    b = WorldBuilder(0)
    b.box((10.0, 0.0, 2.0), (1.0, 1.0, 2.0), material=WALL, label=L.BUILDING)
    world = b.build()
    o = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    h = intersect(world, o, d)
    np.testing.assert_allclose(h.t[:2], [9.0, 1.0])
    assert list(h.kind) == [1, 0, -1] and np.isinf(h.t[2])


def test_ray_casting_first_keeps_the_renderers_threading_layer():
    """numba picks its threading layer at the first parallel launch: ray
    casting before any render (a synthetic dataset generated in the process
    that then trains) must not pick the OpenMP layer, which loads a second
    libgomp beside torch's."""
    code = textwrap.dedent("""
        import os
        import numba, numpy as np, torch
        from fpgs_flow.samples.city import SIZES, build_city_world
        from fpgs_flow.samples.raycast import intersect
        intersect(build_city_world(SIZES["tiny"], 0), np.array([[0.0, 0.0, 10.0]]), np.array([[0.0, 0.0, -1.0]]),
                  backend="numba")
        maps = open("/proc/self/maps").read() if os.path.exists("/proc/self/maps") else ""
        print(numba.threading_layer(), len({line.split()[-1] for line in maps.splitlines() if "libgomp" in line}))
    """)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "workqueue"
    assert int(out[1]) <= 1  # torch's own libgomp at most
