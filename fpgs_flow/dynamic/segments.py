"""Segments of a drive: overlapping windows along its trajectory, each
reconstructed alone, merged back into one scene by ownership.

The trajectory is the sequence's posed frames in frame order, each frame at
the mean centre of its cameras; the coordinate along it is either the arc
length of that polyline in metres (turns, stops and any speed are measured
as driven) or the frame's ordinal. For a trajectory of length ``L`` and a
window ``length`` with ``overlap``, there are ``n = ceil((L - overlap) /
(length - overlap))`` windows of equal length at most ``length``; window
``k`` is ``[b_k, b_{k+1} + overlap)`` with ``b_k = k (L - overlap) / n``, so
consecutive windows share exactly ``overlap``. A window's **core** is the
window less half the overlap on each inner side; the cores tile the
trajectory, so:

- a frame is owned by the segment whose core holds its coordinate (once);
- a static Gaussian is owned by the owner of the trajectory frame nearest to
  its mean; one farther than ``far_m`` from the trajectory (sky, distant
  facades, which every segment fits in its own way) is owned by the segment
  whose core frames' cameras see it most: the frames that render it most;
- an instance (a track of boxes) is owned by the segment that sees it in
  the most of its own frames: the frames in whose cameras a corner of the
  instance's box lies in the image, in front of the camera. Datasets box a
  car over its whole span, seen or not, so the span alone says little.
  An instance no camera sees goes to the owner of its track's middle frame.

Merging keeps from each segment only what it owns: no Gaussian, and no
instance, comes out twice.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fpgs_flow.errors import UserInputError

from .boxes import BoxTracks, InstanceTrack, read_document

Unit = Literal["m", "frames"]
FORMAT_VERSION = 1


def segment_label(index: int, count: int) -> str:
    """The ``segment`` partition value of segment ``index`` of ``count``."""
    return f"s{index:03d}of{count:03d}"


@dataclass(frozen=True)
class FrameCameras:
    """Every posed camera of a sequence: its frame, pose and intrinsics."""

    frame: np.ndarray  # (C,) int64 frame index
    cam_to_world: np.ndarray  # (C, 4, 4) OpenCV camera to world
    intrinsics: np.ndarray  # (C, 6) fx, fy, cx, cy, width, height

    @classmethod
    def from_rows(cls, rows: list[dict[str, Any]]) -> FrameCameras:
        """The cameras of frames.parquet rows (one sequence)."""
        if not rows:
            raise UserInputError("no posed frames to make a trajectory of")
        c2w = np.stack([np.asarray(r["cam_to_world"], np.float64).reshape(4, 4) for r in rows])
        if not np.all(np.isfinite(c2w)):
            raise UserInputError("cam_to_world holds non-finite values")
        intr = np.array([[float(r[k]) for k in ("fx", "fy", "cx", "cy", "width", "height")] for r in rows])
        return cls(np.array([int(r["frame_index"]) for r in rows], np.int64), c2w, intr)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(frame indices ascending, (F, 3) positions): each frame at the
        mean centre of its cameras."""
        frames = np.unique(self.frame)
        pos = np.stack([self.cam_to_world[self.frame == f, :3, 3].mean(axis=0) for f in frames])
        return frames, pos

    def see_points(self, xyz: np.ndarray, which: np.ndarray) -> np.ndarray:
        """(N,) bool: the points inside the image of a camera of ``which`` (bool mask), in front of it."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        out = np.zeros(len(xyz), bool)
        for i in np.flatnonzero(which):
            w2c = np.linalg.inv(self.cam_to_world[i])
            p = xyz @ w2c[:3, :3].T + w2c[:3, 3]
            fx, fy, cx, cy, w, h = self.intrinsics[i]
            z = np.where(p[:, 2] > 1e-3, p[:, 2], np.nan)
            with np.errstate(invalid="ignore"):
                u, v = fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy
                out |= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return out

    def view_counts(self, xyz: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
        """(N, n_groups) int: how many cameras of each group (``group``: one
        per camera) have each point in their image, in front of them."""
        out = np.zeros((len(xyz), n_groups), np.int32)
        for i in range(len(self.frame)):
            one = np.zeros(len(self.frame), bool)
            one[i] = True
            out[:, int(group[i])] += self.see_points(xyz, one)
        return out

    def sees(self, track: InstanceTrack) -> np.ndarray:
        """The frame indices at which some camera has a corner of the
        track's box inside its image, in front of it."""
        corners = np.array([[x, y, z, 1.0] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
        seen = set()
        for i, f in enumerate(self.frame):
            if int(f) in seen:
                continue
            box = track.box_at(float(f))
            if box is None:
                continue
            w2c = np.linalg.inv(self.cam_to_world[i])
            p = (corners @ box.T) @ w2c.T
            fx, fy, cx, cy, w, h = self.intrinsics[i]
            z = p[:, 2]
            front = z > 1e-3
            u = fx * p[front, 0] / z[front] + cx
            v = fy * p[front, 1] / z[front] + cy
            if np.any((u >= 0) & (u < w) & (v >= 0) & (v < h)):
                seen.add(int(f))
        return np.array(sorted(seen), np.int64)


def arc_length(positions: np.ndarray) -> np.ndarray:
    """Cumulative length (metres) of the polyline through ``positions``."""
    step = np.linalg.norm(np.diff(np.asarray(positions, np.float64), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def window_bounds(total: float, length: float, overlap: float, integral: bool = False) -> np.ndarray:
    """``b_0 .. b_n`` (see the module doc): window k is [b_k, b_{k+1} + overlap).
    ``integral``: bounds rounded to whole frames."""
    if not 0 <= overlap < length:
        raise UserInputError(f"segment overlap {overlap} must be >= 0 and below the length {length}")
    if total <= length:  # one window, the whole trajectory
        return np.array([0.0, float(total)])
    n = math.ceil((total - overlap) / (length - overlap) - 1e-9)
    b = np.arange(n + 1) * ((total - overlap) / n)
    return np.round(b) if integral else b


@dataclass(frozen=True)
class SegmentLayout:
    """The segments of one sequence's trajectory."""

    sequence: str | None
    unit: Unit
    length: float
    overlap: float
    frames: np.ndarray  # (F,) posed frame indices, ascending
    positions: np.ndarray  # (F, 3) trajectory points
    coord: np.ndarray  # (F,) coordinate along the trajectory (metres or ordinal)
    bounds: np.ndarray  # (n + 1,) window starts b_k (see the module doc)
    cameras: FrameCameras | None = None  # None: instances are owned by their middle frame

    @classmethod
    def build(cls, cameras: FrameCameras, *, unit: Unit, length: float, overlap: float,
              sequence: str | None = None) -> SegmentLayout:
        frames, positions = cameras.trajectory()
        if unit == "m":
            coord = arc_length(positions)
            total = float(coord[-1])
        else:
            coord, total = np.arange(len(frames), dtype=np.float64), float(len(frames))
        bounds = window_bounds(total, float(length), float(overlap), integral=unit == "frames")
        layout = cls(sequence, unit, float(length), float(overlap), frames, positions, coord, bounds, cameras)
        for k in range(layout.count):
            if not len(layout.window_frames(k)):
                raise UserInputError(f"segment {layout.ids[k]} holds no frame: the trajectory jumps over it; "
                                     f"use a longer length_{'m' if unit == 'm' else 'frames'}")
        return layout

    # ------------------------------------------------------------ windows
    @property
    def count(self) -> int:
        return len(self.bounds) - 1

    @property
    def ids(self) -> list[str]:
        return [segment_label(k, self.count) for k in range(self.count)]

    def index_of(self, segment_id: str) -> int:
        try:
            return self.ids.index(segment_id)
        except ValueError:
            raise UserInputError(f"segment {segment_id!r} is not one of {', '.join(self.ids)}") from None

    def window(self, k: int) -> tuple[float, float]:
        """[start, end) of window k along the trajectory (the last one closed)."""
        ov = self.overlap if self.count > 1 else 0.0
        return float(self.bounds[k]), float(self.bounds[k + 1] + ov)

    def core(self, k: int) -> tuple[float, float]:
        """[start, end) of the core of window k; the outer ends are unbounded."""
        half = 0.5 * self.overlap
        lo = -math.inf if k == 0 else float(self.bounds[k]) + half
        hi = math.inf if k == self.count - 1 else float(self.bounds[k + 1]) + half
        return lo, hi

    def window_mask(self, k: int) -> np.ndarray:
        """(F,) bool: the trajectory frames in window k."""
        lo, hi = self.window(k)
        return (self.coord >= lo) & ((self.coord < hi) | (k == self.count - 1))

    def window_frames(self, k: int) -> np.ndarray:
        return self.frames[self.window_mask(k)]

    @property
    def frame_owner(self) -> np.ndarray:
        """(F,) the segment whose core holds each trajectory frame."""
        inner = self.bounds[1:-1] + 0.5 * self.overlap
        return np.searchsorted(inner, self.coord, side="right").astype(np.int64)

    # ---------------------------------------------------------- ownership
    def owner_of_frames(self, frame_indices: np.ndarray) -> np.ndarray:
        """Owner of (possibly unposed) frame indices: that of the nearest posed frame."""
        f = np.asarray(frame_indices, np.float64).reshape(-1)
        j = np.clip(np.searchsorted(self.frames, f), 1, max(len(self.frames) - 1, 1))
        left = np.clip(j - 1, 0, len(self.frames) - 1)
        right = np.clip(j, 0, len(self.frames) - 1)
        pick = np.where(np.abs(self.frames[left] - f) <= np.abs(self.frames[right] - f), left, right)
        return self.frame_owner[pick]

    def nearest_frame(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) ordinal of the trajectory frame nearest to each point."""
        from scipy.spatial import cKDTree

        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        if not len(xyz):
            return np.zeros(0, np.int64)
        return cKDTree(self.positions).query(xyz)[1].astype(np.int64)

    def owner_of_points(self, xyz: np.ndarray, far_m: float | None = None) -> np.ndarray:
        """(N,) owner of world points: the owner of their nearest trajectory
        frame; with ``far_m``, a point farther than that from the trajectory
        (sky, distant facades: each segment fits its own) goes to the segment
        whose core frames' cameras see it most, when any does."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        nearest = self.nearest_frame(xyz)
        owner = self.frame_owner[nearest]
        if far_m is None or self.cameras is None or not len(xyz):
            return owner
        far = np.flatnonzero(np.linalg.norm(xyz - self.positions[nearest], axis=1) > far_m)
        if len(far):
            counts = self.cameras.view_counts(xyz[far], self.owner_of_frames(self.cameras.frame), self.count)
            seen = counts.max(axis=1) > 0
            owner[far[seen]] = np.argmax(counts[seen], axis=1)  # ties: the earlier segment
        return owner

    def points_in_window(self, xyz: np.ndarray, k: int) -> np.ndarray:
        """(N,) bool: the points whose nearest trajectory frame is in window k."""
        return self.window_mask(k)[self.nearest_frame(xyz)]

    def points_for_window(self, xyz: np.ndarray, k: int) -> np.ndarray:
        """(N,) bool: the points window k reconstructs: those nearest to its
        frames and those its cameras see (in front, inside the image; no
        occlusion test), e.g. a street ahead of the window's last frame."""
        keep = self.points_in_window(xyz, k)
        if self.cameras is not None:
            keep |= self.cameras.see_points(xyz, np.isin(self.cameras.frame, self.window_frames(k)))
        return keep

    def seen_frames(self, track: InstanceTrack) -> np.ndarray:
        """The posed frames that see the track's box (all its frames in
        range when the layout has no cameras)."""
        if self.cameras is not None:
            return self.cameras.sees(track)
        return self.frames[(self.frames >= track.span[0]) & (self.frames <= track.span[1])]

    def instance_owner(self, track: InstanceTrack, seen: np.ndarray | None = None,
                       among: list[int] | None = None) -> int:
        """The segment owning most of the frames that see the instance
        (``seen``: :meth:`seen_frames`, if known); the owner of its middle
        annotated frame when none does. ``among``: only these segments
        compete (those that reconstructed it)."""
        seen = self.seen_frames(track) if seen is None else seen
        allowed = np.zeros(self.count, bool)
        allowed[among if among is not None else slice(None)] = True
        counts = np.bincount(self.owner_of_frames(seen), minlength=self.count) if len(seen) else np.zeros(self.count)
        if (counts[allowed] > 0).any():
            return int(np.argmax(np.where(allowed, counts, -1)))  # ties: the earlier segment
        middle = int(self.owner_of_frames(np.array([track.frames[len(track.frames) // 2]]))[0])
        return middle if allowed[middle] else int(np.flatnonzero(allowed)[0])

    def tracks_of(self, tracks: BoxTracks, k: int) -> BoxTracks:
        """The instances window k reconstructs: those seen from its frames,
        and those it owns (whole tracks: boxes outside the window are never
        drawn by its views)."""
        window = {int(f) for f in self.window_frames(k)}
        keep = {}
        for i, t in tracks.tracks.items():
            seen = self.seen_frames(t)
            if window.intersection(seen.tolist()) or self.instance_owner(t, seen) == k:
                keep[i] = t
        return BoxTracks(tracks.sequence, keep, dict(tracks.frame_times))

    def boundary_distance(self, frame_indices: np.ndarray) -> np.ndarray:
        """Distance along the trajectory (in the layout's unit) of frames to
        the nearest inner core boundary (inf with one segment)."""
        inner = self.bounds[1:-1] + 0.5 * self.overlap
        if not len(inner):
            return np.full(len(np.atleast_1d(frame_indices)), np.inf)
        idx = np.searchsorted(self.frames, np.asarray(frame_indices, np.int64))
        c = self.coord[np.clip(idx, 0, len(self.coord) - 1)]
        return np.min(np.abs(c[:, None] - inner[None, :]), axis=1)

    # --------------------------------------------------------------- file
    def to_dict(self) -> dict[str, Any]:
        owner = self.frame_owner
        return {
            "format_version": FORMAT_VERSION, "sequence": self.sequence, "unit": self.unit,
            "length": self.length, "overlap": self.overlap, "bounds": self.bounds.tolist(),
            "total": float(self.coord[-1]) if self.unit == "m" else len(self.frames),
            "segments": [{"segment": sid, "window": list(self.window(k)), "core": [str(c) if math.isinf(c) else c
                                                                                  for c in self.core(k)],
                          "frames": [int(f) for f in self.window_frames(k)],
                          "owned_frames": [int(f) for f in self.frames[owner == k]]}
                         for k, sid in enumerate(self.ids)],
            "trajectory": {"frames": self.frames.tolist(), "positions": self.positions.tolist(),
                           "coord": self.coord.tolist()},
            **({"cameras": {"frame": self.cameras.frame.tolist(),
                            "cam_to_world": self.cameras.cam_to_world.reshape(-1, 16).tolist(),
                            "intrinsics": self.cameras.intrinsics.tolist()}} if self.cameras is not None else {}),
        }

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=1))
        return p

    @classmethod
    def load(cls, path: str | Path) -> SegmentLayout:
        p = Path(path)
        if p.is_dir():
            p = p / "segments.json"
        try:
            d = read_document(p, FORMAT_VERSION)
        except FileNotFoundError:
            raise UserInputError(f"{p}: segments file not found") from None
        try:
            t, c = d["trajectory"], d.get("cameras")
            cams = None if c is None else FrameCameras(np.asarray(c["frame"], np.int64),
                                                       np.asarray(c["cam_to_world"], np.float64).reshape(-1, 4, 4),
                                                       np.asarray(c["intrinsics"], np.float64).reshape(-1, 6))
            return cls(d.get("sequence"), d["unit"], float(d["length"]), float(d["overlap"]),
                       np.asarray(t["frames"], np.int64), np.asarray(t["positions"], np.float64).reshape(-1, 3),
                       np.asarray(t["coord"], np.float64), np.asarray(d["bounds"], np.float64), cams)
        except (KeyError, TypeError, ValueError) as exc:
            raise UserInputError(f"{p}: {exc}") from None


def boundary_summary(layout: SegmentLayout, frames: list[int], psnr_per_view: list[float],
                     near: float) -> dict[str, Any]:
    """Per-view PSNR of test frames with their distance to the nearest
    segment boundary, and the mean PSNR of those within ``near`` of one
    versus the others (None where a group is empty)."""
    dist = layout.boundary_distance(np.asarray(frames, np.int64)) if frames else np.zeros(0)
    psnr = np.asarray(psnr_per_view, np.float64)
    close = dist <= near
    mean = lambda m: float(psnr[m].mean()) if m.any() else None
    return {"unit": layout.unit, "near_boundary": near, "psnr_near_boundary": mean(close),
            "psnr_away_from_boundary": mean(~close), "n_near_boundary": int(close.sum()),
            "per_view": [{"frame": f, "boundary_distance": None if np.isinf(d) else float(d), "psnr": float(p)}
                         for f, d, p in zip(frames, dist, psnr)]}
