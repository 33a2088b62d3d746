"""One entry point for all readers: read a dataset, write its manifest.

The readers are looked up in :mod:`.readers` (the built-ins and plugins);
nothing here knows a format.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from fpgs_flow.errors import UserInputError
from fpgs_flow.recorded_paths import RecordedPaths

from .common import ImageChecker
from .manifest import IngestResult, Manifest, load_manifest, write_manifest
from .readers import detect_reader, get_reader, read_with, reader_options

__all__ = ["CACHE_FILE", "dataset_files", "detect_reader", "ingest", "ingest_sequences", "read_dataset"]

CACHE_FILE = "ingest_cache.json"


def read_dataset(reader: str, root: str | Path, *, checker: ImageChecker | None = None, progress: Callable[[float, str], None] | None = None, **options: Any) -> IngestResult:
    """Run one reader (options are the fields of the reader's options model)."""
    return read_with(get_reader(reader), root, options, checker=checker, progress=progress)


def _checker(out: Path, memo: bool) -> ImageChecker:
    return ImageChecker(out / CACHE_FILE if memo else None)


def ingest(reader: str, root: str | Path, out_dir: str | Path, *, sequences: list[str] | None = None,
           progress: Callable[[float, str], None] | None = None, memo: bool = True,
           paths: RecordedPaths | None = None, **options: Any) -> Manifest:
    """Read ``root`` with ``reader`` and write the manifest into ``out_dir``.

    ``sequences`` (a per-sequence reader: KITTI-360) reads each of them and
    writes one manifest (rows of all sequences concatenated; frame_id and
    sequence keep them apart). With ``memo``, image checks are remembered
    in ``out_dir/ingest_cache.json`` (by file size, mtime, inode and ctime),
    so re-running into the same folder after fixing a dataset only re-reads
    the files that changed; the ingest stage passes ``memo=False``: a stat
    memo holds this machine's inodes and times, which have no place in an
    artifact (two builds of one key must match byte for byte). The manifest
    files are replaced atomically and only once the whole dataset read
    succeeded. ``paths`` says how dataset.json records its paths (the
    ingest stage's: a dataset outside the workspace against the project
    folder, as its key names the dataset's files; default: relative to
    ``out_dir``).
    """
    r = get_reader(reader)
    if sequences is not None and not r.per_sequence:
        raise UserInputError(f"reader {reader} reads one scene: it takes no list of sequences")
    if sequences is not None and not sequences:
        raise UserInputError(f"{root}: {reader} ingest needs a sequence")
    out = Path(out_dir)
    checker = _checker(out, memo)
    parts: list[IngestResult] = []
    try:
        if sequences is None:
            parts.append(read_with(r, root, options, checker=checker, progress=progress))
        for i, seq in enumerate(sequences or []):
            sub = (lambda f, m, i=i: progress((i + f) / len(sequences), m)) if progress else None
            parts.append(read_with(r, root, {**options, "sequence": seq}, checker=checker, progress=sub))
    finally:
        checker.save()  # keep what was checked, even when a later file failed
    merged = _merge(parts)
    merged.extra["images_decoded"] = checker.decoded
    merged.extra["images_reused"] = checker.reused
    write_manifest(merged, out, paths)
    return load_manifest(out, project=paths.project if paths is not None else None)


def ingest_sequences(root: str | Path, sequences: list[str], out_dir: str | Path, *, reader: str = "kitti360",
                     progress: Callable[[float, str], None] | None = None, memo: bool = True, **options: Any) -> Manifest:
    """KITTI-360 (or another per-sequence reader): :func:`ingest` of several sequences into one manifest."""
    return ingest(reader, root, out_dir, sequences=list(sequences), progress=progress, memo=memo, **options)


def _merge(parts: list[IngestResult]) -> IngestResult:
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
    return merged


def _concat_points(a: dict | None, b: dict | None) -> dict | None:
    import numpy as np

    if a is None or b is None:
        return a if b is None else b
    return {k: np.concatenate([np.asarray(a[k]), np.asarray(b[k])]) for k in a}


def dataset_files(reader: str, root: str | Path, **options: Any) -> list[Path]:
    """The files an ingest of ``root`` with these options reads (for cache
    fingerprints), found by listing folders only (nothing is decoded).
    Missing folders give no files; the ingest itself reports them."""
    r = get_reader(reader)
    opts = reader_options(r, options)
    root = Path(root)
    return r.files(root, opts) if root.is_dir() else []
