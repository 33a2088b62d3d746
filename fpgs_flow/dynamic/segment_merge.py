"""Merging the per-segment reconstructions of a drive into one 4D store.

Each segment keeps only what it owns (:mod:`.segments`): its static
Gaussians whose nearest trajectory frame lies in its core, and the
Gaussians of the instances it owns (most of the frames that see one lie in
its core: :meth:`.SegmentLayout.instance_owner`). An instance
seen by several segments thus comes from one of them, with that segment's
track (its learned box corrections, if any). Static rows carry their
segment's index as ``block_id``; instance rows carry -1, so that a spatial
sort (``index_scene``) puts all moving Gaussians, which live in object
coordinates and are drawn by every view, into a few leading row blocks.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.store import GaussianStore, concat_stores

from .boxes import BoxTracks
from .segments import SegmentLayout

#: block_id of the instance rows of a merged drive
INSTANCE_BLOCK = -1


def merged_tracks(layout: SegmentLayout, tracks: Mapping[str, BoxTracks]) -> tuple[BoxTracks, dict[int, str]]:
    """(one BoxTracks of every instance, each from the segment that owns it;
    {instance id: owning segment})."""
    owner_of: dict[int, str] = {}
    for sid in layout.ids:  # from the first segment's track; learned box
        for iid, tr in tracks[sid].tracks.items():  # corrections may move it a little
            if iid not in owner_of:
                have = [k for k, s in enumerate(layout.ids) if iid in tracks[s].tracks]
                owner_of[iid] = layout.ids[layout.instance_owner(tr, among=have)]
    out = {}
    times: dict[int, float] = {}
    seq = None
    for sid in layout.ids:
        t = tracks[sid]
        seq = seq or t.sequence
        times.update(t.frame_times)
        out.update({iid: tr for iid, tr in t.tracks.items() if owner_of[iid] == sid})
    return BoxTracks(seq, dict(sorted(out.items())), dict(sorted(times.items()))), owner_of


def merge_segment_stores(layout: SegmentLayout, stores: Mapping[str, Path], tracks: Mapping[str, BoxTracks],
                         out: Path, progress: Callable[[float, str], None] | None = None,
                         far_m: float | None = None) -> tuple[BoxTracks, dict[str, dict[str, int]]]:
    """Keep each segment's own Gaussians (segment id -> store path) and
    concatenate them into ``out``; returns (the merged tracks, per-segment
    counts). ``far_m``: see :meth:`SegmentLayout.owner_of_points`. Streams
    chunks: never loads a whole store."""
    missing = sorted(set(layout.ids) - set(stores))
    if missing or sorted(set(layout.ids) - set(tracks)):
        raise UserInputError(f"no reconstruction for segment(s) {', '.join(missing or sorted(set(layout.ids) - set(tracks)))}")
    merged, owner_of = merged_tracks(layout, tracks)
    scratch = out.parent / (out.name + ".parts")
    scratch.mkdir(parents=True, exist_ok=True)
    parts, ids, stats = [], [], {}
    try:
        for k, sid in enumerate(layout.ids):
            src = GaussianStore.open(stores[sid])
            mine = np.array(sorted(i for i, s in owner_of.items() if s == sid), np.int64)

            def static(c: dict[str, np.ndarray], k: int = k) -> np.ndarray:
                return (c["instance_id"] < 0) & (layout.owner_of_points(c["means"], far_m) == k)

            def moving(c: dict[str, np.ndarray], mine: np.ndarray = mine) -> np.ndarray:
                return np.isin(c["instance_id"], mine)

            still = src.filter_to(scratch / f"{sid}.static", static, fields_for_mask=("means", "instance_id"))
            inst = src.filter_to(scratch / f"{sid}.instances", moving, fields_for_mask=("instance_id",))
            parts += [still, inst]
            ids += [k, INSTANCE_BLOCK]
            stats[sid] = {"input": src.n, "static_kept": still.n, "instance_gaussians_kept": inst.n,
                          "instances": len(mine), "kept": still.n + inst.n}
            if progress:
                progress((k + 1) / (layout.count + 1), f"kept {still.n + inst.n} of {src.n} Gaussians of {sid}")
        store = concat_stores(parts, out, block_ids=ids)
        store.update_attrs(segments=layout.ids)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return merged, stats
