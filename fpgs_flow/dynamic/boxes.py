"""Per-frame 3D boxes of dynamic instances and their interpolation in time.

A KITTI-360 box is the unit cube [-0.5, 0.5]^3 in object space mapped to the
world by a 4x4 ``obj_to_world`` whose 3x3 part carries the box size (rotation
times scale, as the XML stores it). VEGS places each instance's Gaussians in
that unit cube and moves them with the box of frame t.

Between annotated frames the box is interpolated: the 3x3 part is split by a
polar decomposition into rotation R and a symmetric stretch S (for KITTI boxes
S is the diagonal of box sizes); R is slerped (scipy), S and the translation
are linear. Outside an instance's annotated span it has no box and the
renderer hides it. Timestamps map to fractional frame indices by linear
interpolation of the frames' capture times.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fpgs_flow.errors import UserInputError

#: KITTI-360 label ids of the dynamic classes (car, truck, bus, caravan, trailer).
DYNAMIC_LABEL_IDS = (26, 27, 28, 29, 30)
FORMAT_VERSION = 1


def read_document(p: Path, version: int) -> dict:
    """The JSON object in ``p``, which must say ``format_version: version``;
    bad JSON or another version is one line naming the file (a missing file
    raises FileNotFoundError)."""
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise UserInputError(f"{p}: malformed JSON (line {e.lineno})") from None
    if d.get("format_version") != version:
        raise UserInputError(f"{p}: format_version {d.get('format_version')!r} is not {version}")
    return d


def polar_split(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3x3 ``m`` = R @ S with R a rotation and S symmetric positive (box stretch)."""
    u, s, vt = np.linalg.svd(np.asarray(m, np.float64))
    if np.linalg.det(u @ vt) < 0:  # keep R a proper rotation
        u[:, -1] *= -1
        s[-1] *= -1
    r = u @ vt
    stretch = vt.T @ np.diag(s) @ vt
    return r, stretch


@dataclass
class InstanceTrack:
    """One dynamic instance: its annotated frames (sorted) and boxes."""

    instance_id: int
    semantic_id: int
    label: str
    frames: np.ndarray  # (F,) int64, ascending
    obj_to_world: np.ndarray  # (F, 4, 4) float64

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames, np.int64)
        self.obj_to_world = np.asarray(self.obj_to_world, np.float64).reshape(-1, 4, 4)
        if len(self.frames) == 0 or len(self.frames) != len(self.obj_to_world):
            raise UserInputError(f"instance {self.instance_id}: {len(self.frames)} frames but {len(self.obj_to_world)} boxes")
        order = np.argsort(self.frames, kind="stable")
        self.frames, self.obj_to_world = self.frames[order], self.obj_to_world[order]
        if np.any(np.diff(self.frames) == 0):
            raise UserInputError(f"instance {self.instance_id}: two boxes for one frame")

    @property
    def span(self) -> tuple[int, int]:
        return int(self.frames[0]), int(self.frames[-1])

    def box_at(self, frame: float) -> np.ndarray | None:
        """obj_to_world at a (fractional) frame index; None outside the span."""
        f = float(frame)
        lo, hi = self.span
        if f < lo - 1e-9 or f > hi + 1e-9:
            return None
        j = int(np.searchsorted(self.frames, f, side="right")) - 1
        j = min(max(j, 0), len(self.frames) - 1)
        if abs(f - self.frames[j]) < 1e-9 or j == len(self.frames) - 1:
            return self.obj_to_world[j].copy()
        return interpolate_box(self.obj_to_world[j], self.obj_to_world[j + 1],
                               (f - self.frames[j]) / (self.frames[j + 1] - self.frames[j]))


def interpolate_box(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Box between ``a`` (t = 0) and ``b`` (t = 1): slerp of the rotations,
    linear stretch and translation."""
    from scipy.spatial.transform import Rotation, Slerp

    ra, sa = polar_split(a[:3, :3])
    rb, sb = polar_split(b[:3, :3])
    rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([ra, rb])))([t]).as_matrix()[0]
    out = np.eye(4)
    out[:3, :3] = rot @ ((1 - t) * sa + t * sb)
    out[:3, 3] = (1 - t) * a[:3, 3] + t * b[:3, 3]
    return out


@dataclass
class BoxTracks:
    """The dynamic instances of one sequence plus its frame timeline."""

    sequence: str | None
    tracks: dict[int, InstanceTrack]
    #: frame index -> capture time in seconds (from frames.parquet), may be empty
    frame_times: dict[int, float] = field(default_factory=dict)

    @classmethod
    def from_objects(cls, objects: Any | None, sequence: str | None = None, frames: Any | None = None,
                     label_ids: Iterable[int] = DYNAMIC_LABEL_IDS) -> BoxTracks:
        """Dynamic tracks of an objects.parquet table (pyarrow table or rows);
        ``frames`` (frames.parquet table or rows) gives the timeline."""
        rows = [] if objects is None else (objects.to_pylist() if hasattr(objects, "to_pylist") else list(objects))
        wanted = {int(x) for x in label_ids}
        per: dict[int, list[dict]] = {}
        for r in rows:
            if sequence is not None and r.get("sequence") not in (None, sequence):
                continue
            if int(r.get("semantic_id", -1)) not in wanted or int(r.get("frame_index", -1)) < 0:
                continue
            if r.get("dynamic") is False:
                continue
            if r.get("obj_to_world") is None or len(r["obj_to_world"]) != 16:
                raise UserInputError(f"objects.parquet: instance {r.get('instance_id')} frame {r.get('frame_index')}: "
                                 "obj_to_world must have 16 values")
            per.setdefault(int(r["instance_id"]), []).append(r)
        tracks = {}
        for inst, rs in sorted(per.items()):
            tracks[inst] = InstanceTrack(inst, int(rs[0]["semantic_id"]), str(rs[0].get("label") or ""),
                                         np.array([int(r["frame_index"]) for r in rs]),
                                         np.stack([np.asarray(r["obj_to_world"], np.float64).reshape(4, 4) for r in rs]))
        times: dict[int, float] = {}
        frame_rows = [] if frames is None else (frames.to_pylist() if hasattr(frames, "to_pylist") else list(frames))
        for r in frame_rows:
            if sequence is not None and r.get("sequence") != sequence:
                continue
            ts = r.get("timestamp")
            if ts is not None and np.isfinite(ts) and r.get("frame_index") is not None:
                times[int(r["frame_index"])] = float(ts)
        return cls(sequence, tracks, times)

    @property
    def instance_ids(self) -> list[int]:
        return sorted(self.tracks)

    def transforms_at(self, frame: float) -> dict[int, np.ndarray]:
        """{instance id: obj_to_world} of the instances that exist at ``frame``."""
        out = {}
        for inst, tr in self.tracks.items():
            m = tr.box_at(frame)
            if m is not None:
                out[inst] = m
        return out

    def frame_at_time(self, t: float) -> float:
        """Fractional frame index at capture time ``t`` (seconds)."""
        if not self.frame_times:
            raise UserInputError(f"sequence {self.sequence}: no frame timestamps, give frame indices instead")
        f = np.array(sorted(self.frame_times), np.float64)
        ts = np.array([self.frame_times[int(x)] for x in f])
        if t < ts[0] - 1e-9 or t > ts[-1] + 1e-9:
            raise UserInputError(f"time {t} s is outside the sequence's {ts[0]:.3f}..{ts[-1]:.3f} s")
        return float(np.interp(t, ts, f))

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "sequence": self.sequence,
            "frame_times": {str(k): v for k, v in sorted(self.frame_times.items())},
            "instances": [
                {"instance_id": t.instance_id, "semantic_id": t.semantic_id, "label": t.label,
                 "frames": t.frames.tolist(), "obj_to_world": t.obj_to_world.reshape(len(t.frames), 16).tolist()}
                for t in (self.tracks[i] for i in self.instance_ids)
            ],
        }

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(json.dumps(self.to_dict()))
        return p

    @classmethod
    def load(cls, path: str | Path) -> BoxTracks:
        p = Path(path)
        if p.is_dir():
            p = p / "boxes.json"
        if not p.is_file():
            raise FileNotFoundError(f"{p}: boxes file not found")
        d = read_document(p, FORMAT_VERSION)
        tracks = {}
        for i, e in enumerate(d.get("instances", [])):
            try:
                t = InstanceTrack(int(e["instance_id"]), int(e["semantic_id"]), str(e.get("label", "")),
                                  np.asarray(e["frames"]), np.asarray(e["obj_to_world"], np.float64))
            except (KeyError, ValueError, TypeError) as exc:
                raise UserInputError(f"{p}: instances[{i}]: {exc}") from None
            tracks[t.instance_id] = t
        return cls(d.get("sequence"), tracks, {int(k): float(v) for k, v in d.get("frame_times", {}).items()})

    def with_boxes(self, boxes: Mapping[int, np.ndarray]) -> BoxTracks:
        """A copy with the (F, 4, 4) boxes of some instances replaced."""
        tracks = {i: InstanceTrack(t.instance_id, t.semantic_id, t.label, t.frames.copy(),
                                   np.asarray(boxes.get(i, t.obj_to_world), np.float64).copy())
                  for i, t in self.tracks.items()}
        return BoxTracks(self.sequence, tracks, dict(self.frame_times))


def parse_frame_selection(spec: str, available: Sequence[int]) -> list[float]:
    """Frames from ``"all"``, ``"A:B"`` / ``"A:B:STEP"`` (inclusive, STEP may be
    fractional, e.g. ``4:10:0.5``) or a comma list ``"4,7.5,9"``."""
    s = spec.strip()
    if s == "all":
        return [float(f) for f in sorted(set(int(a) for a in available))]
    if ":" in s:
        parts = s.split(":")
        if len(parts) not in (2, 3):
            raise UserInputError(f"frame range {spec!r}: use START:END or START:END:STEP")
        try:
            a, b = float(parts[0]), float(parts[1])
            step = float(parts[2]) if len(parts) == 3 else 1.0
        except ValueError:
            raise UserInputError(f"frame range {spec!r}: START, END and STEP must be numbers") from None
        if step <= 0 or b < a:
            raise UserInputError(f"frame range {spec!r}: need END >= START and STEP > 0")
        n = int(np.floor((b - a) / step + 1e-9)) + 1
        return [round(a + i * step, 9) for i in range(n)]
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise UserInputError(f"frames {spec!r}: expected 'all', START:END[:STEP] or numbers separated by commas") from None
