"""One entry point for all readers: read a dataset, write its manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from fpgs_flow.errors import UserInputError

from .common import ImageChecker
from .manifest import IngestResult, Manifest, load_manifest, write_manifest

READERS = ("colmap", "kitti360", "nerfstudio")
CACHE_FILE = "ingest_cache.json"


def read_dataset(reader: str, root: str | Path, *, checker: ImageChecker | None = None, progress: Callable[[float, str], None] | None = None, **options: Any) -> IngestResult:
    """Run one reader (options are the reader's keyword arguments)."""
    if reader == "colmap":
        from .colmap import read_colmap

        return read_colmap(root, checker=checker, progress=progress, **options)
    if reader == "kitti360":
        from .kitti360 import read_kitti360

        return read_kitti360(root, checker=checker, progress=progress, **options)
    if reader == "nerfstudio":
        from .nerfstudio import read_nerfstudio

        return read_nerfstudio(root, checker=checker, progress=progress, **options)
    raise UserInputError(f"unknown reader {reader!r}; choose one of {', '.join(READERS)}")


def ingest(reader: str, root: str | Path, out_dir: str | Path, *, progress: Callable[[float, str], None] | None = None, **options: Any) -> Manifest:
    """Read ``root`` with ``reader`` and write the manifest into ``out_dir``.

    Image checks are remembered in ``out_dir/ingest_cache.json`` (by file size,
    mtime, inode and ctime), so re-running into the same folder after fixing a dataset only
    re-reads the files that changed; the manifest files are replaced
    atomically and only once the whole dataset read succeeded.
    """
    out = Path(out_dir)
    checker = ImageChecker(out / CACHE_FILE)
    try:
        result = read_dataset(reader, root, checker=checker, progress=progress, **options)
    finally:
        checker.save()  # keep what was checked, even when a later file failed
    result.extra["images_decoded"] = checker.decoded
    result.extra["images_reused"] = checker.reused
    write_manifest(result, out)
    return load_manifest(out)


def ingest_sequences(root: str | Path, sequences: list[str], out_dir: str | Path, *, progress: Callable[[float, str], None] | None = None, **options: Any) -> Manifest:
    """KITTI-360: ingest several sequences into one manifest (rows of all
    sequences concatenated; frame_id and sequence keep them apart)."""
    out = Path(out_dir)
    checker = ImageChecker(out / CACHE_FILE)
    parts: list[IngestResult] = []
    try:
        for i, seq in enumerate(sequences):
            sub = (lambda f, m, i=i: progress((i + f) / len(sequences), m)) if progress else None
            parts.append(read_dataset("kitti360", root, checker=checker, progress=sub, sequence=seq, **options))
    finally:
        checker.save()
    merged = parts[0]
    for extra in parts[1:]:
        merged.frames += extra.frames
        merged.sequences += extra.sequences
        if extra.objects:
            merged.objects = (merged.objects or []) + extra.objects
        merged.points = _concat_points(merged.points, extra.points)
        merged.dynamic_points = _concat_points(merged.dynamic_points, extra.dynamic_points)
        for k, v in extra.skipped.items():
            merged.skipped[k] = merged.skipped.get(k, 0) + v
    merged.extra["images_decoded"] = checker.decoded
    merged.extra["images_reused"] = checker.reused
    write_manifest(merged, out)
    return load_manifest(out)


def _concat_points(a: dict | None, b: dict | None) -> dict | None:
    import numpy as np

    if a is None or b is None:
        return a if b is None else b
    return {k: np.concatenate([np.asarray(a[k]), np.asarray(b[k])]) for k in a}


def detect_reader(root: str | Path) -> str:
    """Guess the reader from a dataset root's layout."""
    r = Path(root)
    if (r / "transforms.json").is_file():
        return "nerfstudio"
    if (r / "calibration" / "perspective.txt").is_file():
        return "kitti360"
    if (r / "sparse").is_dir():
        return "colmap"
    raise UserInputError(f"{r}: cannot tell the dataset format (no transforms.json, calibration/perspective.txt or sparse/)")


def dataset_files(reader: str, root: str | Path, *, sequence: str | None = None, images_dir: str = "images", transforms: str = "transforms.json") -> list[Path]:
    """The files an ingest of ``root`` reads (for cache fingerprints), found
    by listing folders only (nothing is decoded). Missing folders give no
    files; the ingest itself reports them."""
    r = Path(root)
    if not r.is_dir():
        return []
    files: list[Path] = []

    def tree(d: Path) -> None:
        if d.is_dir():
            files.extend(sorted(p for p in d.rglob("*") if p.is_file()))

    if reader == "colmap":
        tree(r / "sparse")
        tree(r / images_dir)
        for d in ("semantics", "semantic", "depths", "depth"):
            tree(r / d)
    elif reader == "kitti360":
        tree(r / "calibration")
        seqs = [sequence] if sequence else sorted(p.name for p in (r / "data_poses").glob("*") if p.is_dir())
        for s in seqs:
            tree(r / "data_poses" / s)
            tree(r / "data_2d_raw" / s)
            tree(r / "data_2d_semantics" / "train" / s)
            tree(r / "data_3d_semantics" / "train" / s / "static")
            tree(r / "depths" / s)
            for split in ("train", "train_full"):
                f = r / "data_3d_bboxes" / split / f"{s}.xml"
                if f.is_file():
                    files.append(f)
    elif reader == "nerfstudio":
        tf = r / transforms
        if tf.is_file():
            files.append(tf)
            import json

            try:
                meta = json.loads(tf.read_text())
                for fr in meta.get("frames", []):
                    for key in ("file_path", "depth_file_path", "semantic_file_path"):
                        if fr.get(key):
                            p = r / fr[key]
                            if p.is_file():
                                files.append(p)
            except (ValueError, AttributeError):
                pass  # the ingest reports the malformed file
    else:
        raise UserInputError(f"unknown reader {reader!r}; choose one of {', '.join(READERS)}")
    return files
