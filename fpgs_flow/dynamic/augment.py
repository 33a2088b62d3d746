"""Augmented datasets: every posed frame of the chosen cameras of a 4D scene
(static + instance Gaussians placed by the frame's boxes) rendered at the
source resolution, then written as a KITTI-360 tree whose images are the
renders and whose other files are the source's, linked.

Two steps, so that the rendering runs as parallel tasks:

- :func:`render_augmented_frames`: one part of a sequence's posed frames
  (every ``count``-th, as the views' chunks are cut) into
  ``image_0X/data_rect/<frame:010d>.png`` plus ``frames.json`` (which frames,
  which cameras);
- :func:`assemble_augmented_dataset`: the parts of every sequence of one
  style into ``data_2d_raw/<seq>/image_0X/data_rect/`` (hard links), the
  source's calibration, poses, timestamps, labels, boxes and LiDAR maps
  beside them, and ``augmentation.json`` listing the source images that were
  not rendered (no pose, or outside the ingested frames) with the reason.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fpgs_flow.data.kitti360_tree import (
    LinkMode,
    check_cameras,
    companion_files,
    image_rel,
    link_file,
    unrendered_images,
)
from fpgs_flow.errors import UserInputError

from .boxes import BoxTracks

Progress = Callable[[float, str], None]

#: the list of rendered frames beside a part's images
FRAMES_FILE = "frames.json"
#: what an augmented tree holds, at its root
SUMMARY_FILE = "augmentation.json"


def posed_frames(rows: Sequence[Mapping[str, Any]], sequence: str | None, cameras: Sequence[str],
                 where: str = "manifest") -> list[Mapping[str, Any]]:
    """The manifest rows of ``sequence`` and ``cameras``, by (frame, camera);
    a camera with no rows is a one-line UserInputError."""
    cams = check_cameras(cameras)
    rows = [r for r in rows if sequence is None or r["sequence"] == sequence]
    seqs = sorted({str(r["sequence"]) for r in rows})
    if len(seqs) > 1:
        raise UserInputError(f"{where}: frames of {len(seqs)} sequences ({', '.join(seqs[:3])}...); render them per "
                             "sequence (partition: sequence_style_chunk or sequence)")
    have = sorted({str(r["camera"]) for r in rows})
    for c in cams:
        if c not in have:
            raise UserInputError(f"{where}: no frames of camera {c!r} in sequence {sequence} (ingested cameras: "
                                 f"{', '.join(have) or 'none'})")
    sel = [r for r in rows if str(r["camera"]) in cams]
    return sorted(sel, key=lambda r: (int(r["frame_index"]), str(r["camera"])))


def render_augmented_frames(gaussians: Any, tracks: BoxTracks, rows: Sequence[Mapping[str, Any]], out_dir: str | Path,
                            *, sequence: str, part: tuple[int, int] = (0, 1), progress: Progress | None = None,
                            far: float | None = None, **render_kwargs: Any) -> list[dict]:
    """Render part ``(index, count)`` of the frames of ``rows``
    (:func:`posed_frames`): every count-th posed frame from the index-th, all
    its cameras (the cost per frame changes along a drive, so strided parts
    take alike), with the boxes of the frame, each at its row's camera and
    size. ``gaussians`` is a GaussianTensors, or a spatially indexed
    GaussianStore from which each image reads only what its camera can see
    (:func:`fpgs_flow.gaussians.visible.read_view`: the same image, without
    holding the whole drive or drawing all of it per frame). ``far``
    (metres, None: no limit) is every image's far plane, on the read and in
    the render (:mod:`fpgs_flow.gaussians.far`). Writes
    ``image_0X/data_rect/<frame:010d>.png`` and ``frames.json``; returns its
    entries."""
    from fpgs_flow.evaluation.parts import of_part
    from fpgs_flow.evaluation.views import write_rgb_png
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.visible import view_source

    from .render import render_at

    seen_by = view_source(gaussians, far=far)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = set(of_part(sorted({int(r["frame_index"]) for r in rows}), part))
    mine = [r for r in rows if int(r["frame_index"]) in frames]
    done = []
    for i, r in enumerate(mine):
        cam, f = str(r["camera"]), int(r["frame_index"])
        # the row's own pose: camera_at() at an integer frame gives this camera, without a search per frame
        camera = Camera.from_row(r)
        fr = render_at(seen_by(camera), tracks, camera, float(f), far=far, **render_kwargs)
        rel = f"image_{cam}/data_rect/{f:010d}.png"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        write_rgb_png(out / rel, fr.rgb)
        done.append({"frame": f, "camera": cam, "image": rel, "width": int(r["width"]), "height": int(r["height"])})
        if progress is not None:
            progress((i + 1) / len(mine), f"rendered frame {f} camera {cam} ({i + 1}/{len(mine)})")
    cameras = sorted({str(r["camera"]) for r in rows})  # asked for: the tree needs each one's every posed frame
    (out / FRAMES_FILE).write_text(json.dumps({"sequence": sequence, "part": list(part), "cameras": cameras,
                                               "frames": done}, indent=1))
    return done


@dataclass(frozen=True)
class SequenceSource:
    """The source of one sequence's tree."""

    sequence: str
    root: Path  # the source dataset root
    frame_range: Sequence[int | None] | None  # the ingested START, END (None: open)
    #: the posed (camera, frame) pairs of the manifest: each one of a camera asked for must be rendered
    posed: Sequence[tuple[str, int]]


def sources_of(manifests: Sequence[Any]) -> list[SequenceSource]:
    """One :class:`SequenceSource` per sequence of the ingest manifests."""
    out = []
    for m in manifests:
        rows = m.frame_rows()
        for seq in m.sequences:
            posed = [(str(r["camera"]), int(r["frame_index"])) for r in rows if r["sequence"] == seq]
            out.append(SequenceSource(seq, Path(m.root), m.info.get("frame_range"), posed))
    return out


def _read_part(folder: Path) -> dict:
    f = folder / FRAMES_FILE
    try:
        return json.loads(f.read_text())
    except FileNotFoundError:
        raise UserInputError(f"{f}: not found (is {folder} an augment_frames output?)") from None
    except json.JSONDecodeError as e:
        raise UserInputError(f"{f}: invalid JSON at line {e.lineno}: {e.msg}") from None


def _rendered_by_sequence(parts: Sequence[Path], known: Sequence[str]
                          ) -> tuple[dict[str, dict[tuple[str, int], Path]], dict[str, set[str]]]:
    """(camera, frame) -> rendered PNG, and the cameras asked for, per
    sequence, from the parts' frames.json."""
    out: dict[str, dict[tuple[str, int], Path]] = {s: {} for s in known}
    asked: dict[str, set[str]] = {s: set() for s in known}
    for folder in parts:
        part = _read_part(folder)
        seq = part.get("sequence")
        if seq not in out:
            raise UserInputError(f"{folder / FRAMES_FILE}: frames of sequence {seq!r}, which no manifest input holds "
                                 f"({', '.join(known)})")
        asked[seq] |= {str(c) for c in part.get("cameras", [])}
        for e in part["frames"]:
            key = (str(e["camera"]), int(e["frame"]))
            if key in out[seq]:
                raise UserInputError(f"{folder / FRAMES_FILE}: frame {key[1]} camera {key[0]} is rendered by two "
                                     "parts (are the inputs one render's chunks?)")
            out[seq][key] = folder / e["image"]
    return out, asked


def assemble_augmented_dataset(out_dir: str | Path, sources: Sequence[SequenceSource], parts: Sequence[Path], *,
                               style: str | None = None, link: LinkMode = "hard",
                               progress: Progress | None = None) -> dict:
    """Write the KITTI-360 tree of ``sources`` into ``out_dir`` from the
    rendered ``parts`` (:func:`render_augmented_frames` folders): the renders
    at the official image paths (hard links), the source's other files of
    the rendered cameras (:func:`companion_files`: linked, or copied), and
    ``augmentation.json``. A posed frame that no part rendered, or one
    rendered twice, is an error: a sequence's tree is whole or not written.
    A sequence no part rendered is left out. Returns the summary written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    by_seq, asked = _rendered_by_sequence(parts, [s.sequence for s in sources])
    summary: dict[str, Any] = {"style": style, "sequences": {}}
    linked = {"hard": 0, "copy": 0}
    todo = [s for s in sources if by_seq[s.sequence]]
    if not todo:
        raise UserInputError("the render inputs hold no frames (is the frames input connected to augment_frames?)")
    for k, sp in enumerate(todo):
        rendered = by_seq[sp.sequence]
        cams = sorted(asked[sp.sequence] | {c for c, _ in rendered})
        missing = sorted((f, c) for c, f in sp.posed if c in cams and (c, f) not in rendered)
        if missing:
            raise UserInputError(f"sequence {sp.sequence}: frame {missing[0][0]} camera {missing[0][1]} of the manifest "
                                 f"is not rendered ({len(missing)} missing; are all chunks of the render inputs?)")
        order = sorted(rendered.items(), key=lambda kv: (kv[0][1], kv[0][0]))
        for i, ((c, f), src) in enumerate(order):
            linked[link_file(src, out / image_rel(sp.sequence, c, f), "hard")] += 1  # renders: in the workspace
            if progress is not None and (i % 50 == 0 or i + 1 == len(order)):
                progress((k + 0.9 * (i + 1) / len(order)) / len(todo), f"{sp.sequence}: linked {i + 1} images")
        companions = companion_files(sp.root, sp.sequence, cams)
        for rel in companions:
            if (out / rel).exists():  # calibration/, which the sequences of one tree share
                if (out / rel).read_bytes() != (sp.root / rel).read_bytes():
                    raise UserInputError(f"{sp.root / rel}: differs from the {rel} of sequence {todo[0].sequence}; "
                                         "the sequences of one KITTI-360 tree share one calibration")
                continue
            linked[link_file(sp.root / rel, out / rel, link)] += 1
        not_rendered = unrendered_images(sp.root, sp.sequence, cams, list(rendered), sp.frame_range)
        summary["sequences"][sp.sequence] = {
            "cameras": cams, "frames": len({f for _, f in rendered}), "images": len(rendered),
            "frame_range": list(sp.frame_range) if sp.frame_range else None,
            "source_files": len(companions), "not_rendered": not_rendered}
        if progress is not None:
            progress((k + 1) / len(todo), f"{sp.sequence}: {len(rendered)} images, {len(not_rendered)} not rendered")
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=1))
    summary["files"] = linked  # how they were linked depends on the file system: recorded, not in the tree
    return summary
