"""Writing a KITTI-360 tree whose images are replaced (an augmented dataset):
the official paths of a sequence's images, the source files that go with
them (calibration, poses, timestamps, 2D labels, 3D boxes, LiDAR maps), and
the images on disk that have no pose. The readers of the layout are
:mod:`.kitti360` and :mod:`.kitti360_files`."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal

from fpgs_flow.errors import UserInputError

from .kitti360_files import CAMERAS

#: how a source file enters the tree: a hard link (no bytes copied; a copy
#: where the file systems differ) or always a copy
LinkMode = Literal["hard", "copy"]


def check_cameras(cameras: Iterable[str]) -> tuple[str, ...]:
    """The cameras as KITTI-360 names ("0" -> "00"); an unknown one is a
    one-line UserInputError."""
    out = tuple(str(c).strip().zfill(2) for c in cameras)
    bad = [c for c in out if c not in CAMERAS]
    if bad:
        raise UserInputError(f"camera {bad[0]!r} is not a KITTI-360 perspective camera (choose from {', '.join(CAMERAS)})")
    if not out or len(set(out)) != len(out):
        raise UserInputError(f"cameras {list(out)}: give each of {', '.join(CAMERAS)} at most once, at least one")
    return out


def image_rel(sequence: str, camera: str, frame: int) -> str:
    """The official path of a rectified image, relative to the root."""
    return f"data_2d_raw/{sequence}/image_{camera}/data_rect/{int(frame):010d}.png"


def _files_under(root: Path, rel: str) -> list[str]:
    """Relative paths of the files under ``root/rel`` (or ``rel`` itself)."""
    top = root / rel
    if top.is_file():
        return [rel]
    out = []
    for dirpath, _dirs, names in os.walk(top):
        out += [(Path(dirpath) / n).relative_to(root).as_posix() for n in names]
    return sorted(out)


def companion_files(root: str | Path, sequence: str, cameras: Sequence[str]) -> list[str]:
    """The source files (relative to ``root``) an augmented tree of
    ``sequence`` keeps as they are: calibration/, data_poses/<seq>/, each
    camera's timestamps.txt, its 2D labels (data_2d_semantics/train/<seq>/
    image_0X/), the 3D boxes (data_3d_bboxes/{train,train_full}/<seq>.xml),
    the LiDAR maps (data_3d_semantics/train/<seq>/) and, where the source
    has them, depths/<seq>/image_0X/ (the synthetic drive's depth maps)."""
    root = Path(root)
    rels = ["calibration", f"data_poses/{sequence}", f"data_3d_semantics/train/{sequence}",
            *(f"data_3d_bboxes/{split}/{sequence}.xml" for split in ("train", "train_full"))]
    for c in cameras:
        rels += [f"data_2d_raw/{sequence}/image_{c}/timestamps.txt", f"data_2d_semantics/train/{sequence}/image_{c}",
                 f"depths/{sequence}/image_{c}"]
    return [f for rel in rels if (root / rel).exists() for f in _files_under(root, rel)]


def link_file(src: Path, dst: Path, mode: LinkMode = "hard") -> str:
    """Put ``src`` at ``dst`` (parents made): "hard" when hard-linked, else
    "copy" (``mode`` copy, or a file system without links between the two)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if mode == "hard":
        try:
            os.link(src, dst)
            return "hard"
        except OSError:
            pass  # another device, or no hard links: the bytes are copied
    shutil.copy2(src, dst)
    return "copy"


def source_images(root: str | Path, sequence: str, camera: str) -> list[int]:
    """Frame indices of the rectified images of one camera on disk."""
    d = Path(root) / "data_2d_raw" / sequence / f"image_{camera}" / "data_rect"
    return sorted(int(p.stem) for p in d.glob("*.png") if p.stem.isdigit()) if d.is_dir() else []


def pose_file(root: str | Path, sequence: str) -> Path | None:
    """The pose file the reader takes (poses.txt, else cam0_to_world.txt)."""
    d = Path(root) / "data_poses" / sequence
    return next((d / n for n in ("poses.txt", "cam0_to_world.txt") if (d / n).is_file()), None)


def posed_frame_indices(path: Path) -> set[int]:
    """The frame indices a pose file lists (the first number of each line;
    the ingest has checked the rest)."""
    out = set()
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.add(int(line.split()[0]))
            except ValueError:
                raise UserInputError(f"{path} line {n}: expected a frame index, got {line.split()[0][:30]!r}") from None
    return out


def unrendered_images(root: str | Path, sequence: str, cameras: Sequence[str], rendered: Iterable[tuple[str, int]],
                      frame_range: Sequence[int | None] | None = None) -> list[dict]:
    """The source images of ``cameras`` that are not among ``rendered``
    (camera, frame), each ``{frame, camera, reason}``: no pose in the pose
    file (the reader skips such images too), or outside the frame range the
    scene was ingested from."""
    done = {(str(c), int(f)) for c, f in rendered}
    pf = pose_file(root, sequence)
    posed = posed_frame_indices(pf) if pf is not None else set()
    start, end = (list(frame_range) + [None, None])[:2] if frame_range else (None, None)
    out = []
    for c in cameras:
        for f in source_images(root, sequence, c):
            if (c, f) in done:
                continue
            if f not in posed:
                reason = f"no pose in data_poses/{sequence}/{pf.name if pf else 'poses.txt'}"
            elif (start is not None and f < start) or (end is not None and f > end):
                reason = f"outside the ingested frames {'' if start is None else start}:{'' if end is None else end}"
            else:
                reason = "posed but not rendered"
            out.append({"frame": f, "camera": c, "reason": reason})
    return sorted(out, key=lambda r: (r["frame"], r["camera"]))
