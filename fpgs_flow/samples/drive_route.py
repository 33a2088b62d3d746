"""Curved routes of the long synthetic drives (:mod:`.drive`, sizes whose
``route`` is set): a road centreline of axis-aligned legs joined by
circular arcs, parametrised by arc length, with the ego car, its parked and
moving neighbours placed in lanes offset from it.

The road is four lanes wide (two per direction, a parking strip each side):
the ego drives in the outer right lane, cars overtake it in the inner one,
and oncoming cars use both lanes of the other side. Cars in one lane share
one speed, so they never run into each other; all go straight on beyond the
route's ends, where the road goes on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpgs_flow.data import labels as L
from .world import CAR_HEIGHT, WALL, World, WorldBuilder

ROAD_HALF = 8.6  # four 3.5 m lanes plus a 1.6 m parking strip each side
SIDEWALK = 2.5
#: Lane offsets from the centreline (left of travel is +): ego lane, overtaking, oncoming inner, oncoming outer.
EGO_LANE, PASS_LANE, ONCOMING_IN, ONCOMING_OUT = -5.25, -1.75, 1.75, 5.25
PARKED = 7.6
#: How far the first and last legs' road goes on beyond the route (cars keep driving there).
ROAD_BEYOND = 1500.0


@dataclass(frozen=True)
class RouteSpec:
    legs: tuple[float, ...]  # corner-to-corner leg lengths (m); the first leg heads +X
    turns: tuple[int, ...]  # +1 left / -1 right, one per corner (len(legs) - 1)
    radius: float  # centreline radius of the arcs (m); 9..13 keeps every lane on the road
    start: float  # arc length where the ego starts (m)
    turn_speed: float  # ego speed in the arcs (m per frame); DriveSize.speed on the straights
    cars: tuple[int, int, int, int]  # moving cars: ahead in the ego lane, overtaking, oncoming inner, outer


ROUTES: dict[str, RouteSpec] = {
    "long": RouteSpec((320.0, 280.0, 330.0, 400.0), (1, -1, -1), 12.0, 20.0, 0.75, (4, 10, 10, 10)),
    "long_tiny": RouteSpec((24.0, 24.0, 60.0), (1, -1), 10.0, 2.0, 1.2, (1, 2, 2, 1)),
}


def _dir(h) -> np.ndarray:
    return np.stack([np.cos(h), np.sin(h)], axis=-1)


class Route:
    """The centreline: pieces (s0, length, x0, y0, heading0, curvature)."""

    def __init__(self, spec: RouteSpec) -> None:
        if len(spec.turns) != len(spec.legs) - 1:
            raise ValueError("a route needs one turn per corner between its legs")
        self.spec = spec
        r = spec.radius
        heads = [0.0]
        for t in spec.turns:
            heads.append(heads[-1] + t * np.pi / 2)
        verts = [np.zeros(2)]
        for leg, h in zip(spec.legs, heads):
            verts.append(verts[-1] + leg * _dir(h))
        self.headings, self.vertices = np.array(heads), np.array(verts)
        pieces, s = [], 0.0
        for i, (leg, h) in enumerate(zip(spec.legs, heads)):
            a0 = r if i > 0 else 0.0
            a1 = r if i < len(spec.turns) else 0.0
            p0 = verts[i] + a0 * _dir(h)
            pieces.append((s, leg - a0 - a1, p0[0], p0[1], h, 0.0))
            s += leg - a0 - a1
            if i < len(spec.turns):
                q0 = verts[i + 1] - r * _dir(h)
                pieces.append((s, r * np.pi / 2, q0[0], q0[1], h, spec.turns[i] / r))
                s += r * np.pi / 2
        self.pieces = np.array(pieces)
        self.length = s

    def at(self, s, d=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points (N,2) at arc lengths ``s`` and lateral offsets ``d`` (left +)
        and the centreline headings there; beyond the ends the route goes straight on."""
        s = np.atleast_1d(np.asarray(s, float))
        pc = self.pieces
        i = np.clip(np.searchsorted(pc[:, 0], s, side="right") - 1, 0, len(pc) - 1)
        u, h0, k = s - pc[i, 0], pc[i, 4], pc[i, 5]
        curved = k != 0
        ks = np.where(curved, k, 1.0)
        h = h0 + k * u
        dx = np.where(curved, (np.sin(h) - np.sin(h0)) / ks, u * np.cos(h0))
        dy = np.where(curved, -(np.cos(h) - np.cos(h0)) / ks, u * np.sin(h0))
        normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        p = np.stack([pc[i, 2] + dx, pc[i, 3] + dy], axis=-1) + np.asarray(d, float)[..., None] * normal
        return p, h

    def arcs(self) -> np.ndarray:
        """(start, end) arc length of every arc."""
        pc = self.pieces[self.pieces[:, 5] != 0]
        return np.stack([pc[:, 0], pc[:, 0] + pc[:, 1]], axis=1)

    def leg_rects(self, half: float) -> list[tuple[float, float, float, float]]:
        """Axis-aligned (x0, y0, x1, y1) of every leg widened by ``half``; the
        corner squares are covered by both neighbours, the ends run on."""
        rects = []
        n = len(self.spec.legs)
        for i in range(n):
            a, b = self.vertices[i].copy(), self.vertices[i + 1].copy()
            along = _dir(self.headings[i])
            a -= along * (ROAD_BEYOND if i == 0 else half)
            b += along * (ROAD_BEYOND if i == n - 1 else half)
            lo, hi = np.minimum(a, b) - half * np.abs(along[::-1]), np.maximum(a, b) + half * np.abs(along[::-1])
            rects.append((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))
        return rects


def ego_arc_lengths(route: Route, speed: float, n: int) -> np.ndarray:
    """Arc length of the ego at each of ``n`` frames: ``speed`` on straights,
    slowing to the turn speed in the arcs (linear ramps one radius long)."""
    arcs, ramp = route.arcs(), route.spec.radius
    s = np.empty(n)
    s[0] = route.spec.start
    for f in range(1, n):
        gap = np.maximum(np.maximum(arcs[:, 0] - s[f - 1], s[f - 1] - arcs[:, 1]), 0.0).min() if len(arcs) else np.inf
        w = float(np.clip(1.0 - gap / ramp, 0.0, 1.0))
        s[f] = s[f - 1] + speed - (speed - route.spec.turn_speed) * w
    return s


def _overlaps(box: tuple, rects: list) -> bool:
    return any(box[0] < r[2] and box[2] > r[0] and box[1] < r[3] and box[3] > r[1] for r in rects)


def build_route_static(route: Route, seed: int, end: float) -> tuple[World, list[dict]]:
    """Roads along the legs, buildings and trees along both sides (kept off
    every road and each other) and parked cars on the curbs away from the
    corners, up to arc length ``end``. Parked cars are returned as static objects."""
    rng = np.random.default_rng(seed)
    b = WorldBuilder(seed)
    band = ROAD_HALF + SIDEWALK
    b.roads += route.leg_rects(ROAD_HALF)
    b.sidewalks += route.leg_rects(band)
    taken: list[tuple] = []
    n, r = len(route.spec.legs), route.spec.radius
    for i, leg in enumerate(route.spec.legs):
        v0, along, h = route.vertices[i], _dir(route.headings[i]), float(route.headings[i])
        left = np.array([-along[1], along[0]])
        # past the corners too: the outside of a turn gets its buildings (the overlap test keeps the inside clear)
        a_end = min(leg, end - sum(route.spec.legs[:i]) + 60.0) if i == n - 1 else leg + band + 14.0
        a_start = -40.0 if i == 0 else -band - 14.0
        for side in (-1.0, 1.0):
            a = a_start
            while a < a_end:  # buildings: width along the leg, depth across
                w, depth, hgt = float(rng.uniform(8.0, 14.0)), float(rng.uniform(8.0, 12.0)), float(rng.uniform(7.0, 18.0))
                setback = band + 1.0 + float(rng.uniform(0.0, 1.5))
                c = v0 + (a + w / 2) * along + side * (setback + depth / 2) * left
                half = np.abs(along) * (w / 2 - 0.3) + np.abs(left) * depth / 2
                foot = (c[0] - half[0], c[1] - half[1], c[0] + half[0], c[1] + half[1])
                if not _overlaps(foot, b.sidewalks) and not _overlaps(foot, taken):
                    taken.append(foot)
                    b.box((c[0], c[1], hgt / 2), (half[0], half[1], hgt / 2), material=WALL, label=L.BUILDING, color=int(rng.integers(0, 5)))
                a += w
            a = a_start + float(rng.uniform(0, 5))
            while a < a_end:
                p = v0 + a * along + side * (ROAD_HALF + SIDEWALK * 0.55) * left
                if not _overlaps((p[0] - 1, p[1] - 1, p[0] + 1, p[1] + 1), b.roads):
                    b.tree(float(p[0]), float(p[1]), float(rng.uniform(2.6, 3.6)), float(rng.uniform(1.2, 1.8)))
                a += float(rng.uniform(8.0, 12.0))
    static_objects = []
    clear = r + 3.5  # no parking where the lanes turn (an arc starts one radius before its corner)
    for i, leg in enumerate(route.spec.legs):
        v0, along, h = route.vertices[i], _dir(route.headings[i]), float(route.headings[i])
        left = np.array([-along[1], along[0]])
        lo = clear if i > 0 else -40.0
        hi = min(leg - clear, end - sum(route.spec.legs[:i]) + 60.0) if i < n - 1 else end - sum(route.spec.legs[:i]) + 60.0
        for side in (-1.0, 1.0):
            a = lo + 8.0
            while a < hi:
                if rng.random() < 0.4:
                    p = v0 + a * along + side * PARKED * left
                    yaw = h if side < 0 else h + np.pi
                    inst = len(static_objects) + 1
                    b.car(float(p[0]), float(p[1]), yaw, int(rng.integers(0, 5)), instance=L.CAR * 1000 + inst)
                    static_objects.append({"instance": inst, "center": (float(p[0]), float(p[1]), CAR_HEIGHT / 2), "yaw": float(yaw)})
                a += float(rng.uniform(7.0, 11.0))
    return b.build(sun_dir=(0.35, -0.45, 0.82)), static_objects


def ego_imu_poses(route: Route, speed: float, n: int, rng: np.random.Generator, imu_h: float = 0.9):
    """(arc lengths (n,), IMU positions (n,3), yaws (n,), pitches (n,)) of the ego in its lane, with a gentle weave."""
    s = ego_arc_lengths(route, speed, n)
    f = np.arange(n, dtype=float)
    xy, _ = route.at(s, EGO_LANE + 0.2 * np.sin(f / 7.0))
    g = np.gradient(xy, axis=0)
    yaw = np.arctan2(g[:, 1], g[:, 0])
    pitch = 0.004 * np.sin(f * 1.3 + float(rng.uniform(0, 6)))
    return s, np.column_stack([xy, np.full(n, imu_h)]), yaw, pitch


def route_cars(route: Route, speed: float, seed: int, ego_s: np.ndarray, first_instance: int) -> list[dict]:
    """Per-frame ground position / yaw of every moving car (the keys of
    :func:`fpgs_flow.samples.drive.moving_cars`, plus its ``kind``)."""
    rng = np.random.default_rng(seed + 5)
    n = len(ego_s)
    t = np.arange(n, dtype=float)
    mean_v = (ego_s[-1] - ego_s[0]) / max(n - 1, 1)
    n_ahead, n_pass, n_in, n_out = route.spec.cars
    lanes = []  # (kind, lateral, direction, speed, start arc lengths)
    v = speed * 1.15  # faster than the ego ever is: pulls away, leaves view ahead
    lanes.append(("ahead", EGO_LANE, 1.0, v, ego_s[0] + 14.0 + 25.0 * np.arange(n_ahead)))
    v = speed * 1.5  # from behind, spread so that they pass the ego all along the drive
    gain = (v - mean_v) * n
    lanes.append(("overtaking", PASS_LANE, 1.0, v, ego_s[0] - 12.0 - gain * np.arange(n_pass) / max(n_pass, 1)))
    for kind, d, vf, phase in (("oncoming", ONCOMING_IN, 0.9, 0.0), ("oncoming", ONCOMING_OUT, 1.1, 0.5)):
        v = speed * vf  # met by the ego all along the drive
        m = n_in if d == ONCOMING_IN else n_out
        span = (ego_s[-1] + v * n) - (ego_s[0] + 30.0)
        lanes.append((kind, d, -1.0, v, ego_s[0] + 30.0 + span * (np.arange(m) + phase) / max(m, 1)))
    cars = []
    for kind, d, direction, v, starts in lanes:
        for s0 in starts:
            s = s0 + float(rng.uniform(0.0, 3.0)) + direction * v * t
            xy, h = route.at(s, d)
            cars.append({"instance": first_instance + len(cars), "color": int(rng.integers(0, 5)), "kind": kind,
                         "x": xy[:, 0], "y": xy[:, 1], "yaw": h if direction > 0 else h + np.pi})
    return cars


def turn_total_deg(yaw: np.ndarray) -> float:
    """Sum of the absolute heading changes along a trajectory (degrees)."""
    return float(np.degrees(np.abs(np.diff(np.unwrap(yaw))).sum()))
