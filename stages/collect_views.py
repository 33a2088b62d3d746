"""Stage ``collect_views``: join the parts of a render partitioned by
``chunk`` (``view_chunks: N`` in the pipeline) into one view set, as an
unchunked render would have written it, for ``evaluate`` and ``report``."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from fpgs_flow.engine import StageContext, StageError, stage

from ._kinds import write_json

#: the index columns that name files of the views folder
FILE_COLUMNS = ("image", "depth", "alpha", "latents")


def _link(src: Path, dst: Path) -> None:
    """A hard link (no bytes copied; the parts stay in the cache), or a copy
    where the file system has none."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


@stage(
    "collect_views",
    version="2",
    inputs={"views": "views"},
    outputs={"views": "views", "views.parquet": "file"},
    partitioning=("none", "style", "sequence_style"),
)
def collect_views(ctx: StageContext) -> None:
    """The chunks' views in the order of the unchunked render; files are
    hard-linked, not copied."""
    from fpgs_flow.evaluation.views import join_chunks, write_index

    from .evaluate import rebased_info

    loaded = ctx.load_by("views", "chunk")  # chunk values (c000of008 ...) sort in chunk order
    parts = [loaded[k] for k in sorted(loaded)]
    out = ctx.output("views")
    out.mkdir(parents=True)
    part_rows, seen, info = [], set(), None
    for i, part in enumerate(parts):
        part_rows.append(part.rows)
        for r in part.rows:
            if r["view_id"] in seen:
                raise StageError(f"{part.folder}: view {r['view_id']} is in two chunks (are the inputs one render's chunks?)")
            seen.add(r["view_id"])
            for col in FILE_COLUMNS:
                if r.get(col):
                    _link(part.folder / r[col], out / r[col])
        if info is None and part.rows:  # the facts of the render, its recorded paths made this folder's
            info = {**rebased_info(part, out), "partition": dict(ctx.partition)}
        ctx.progress((i + 1) / len(parts), f"collected {len(seen)} views")
    try:
        rows = join_chunks(part_rows)
    except ValueError as e:
        raise StageError(f"input 'views': {e} (are the inputs one render's chunks?)") from None
    if not rows:
        raise StageError("input 'views': the chunks hold no views")
    write_index(rows, ctx.output("views.parquet"))
    write_json(out / "_info.json", {**info, "chunks": len(parts)})
    ctx.record(views=len(rows), chunks=len(parts))
