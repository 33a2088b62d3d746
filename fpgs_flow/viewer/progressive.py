"""A scene sent to the browser in levels, most important Gaussians first.

Software WebGL (and a laptop without a strong GPU) takes tens of seconds
to sort and draw a million splats, and nothing appears before all of them
have arrived. So the viewer sends a first level of ``first`` Gaussians,
picked from a quick pass over at most :data:`QUICK_PASS_ROWS` rows of the
scene, and then the rest of the budget in levels ``factor`` times larger,
in order of importance, each once the browser has drawn the one before.
Every level is a splat group of its own; viser's client sorts all groups
together, so the levels composite as one scene.
"""

from __future__ import annotations

import numpy as np

from .budget import SplatRows, select

#: the first level: what software WebGL sorts and draws within seconds
#: (benchmarks/bench_viewer.py measures it)
DEFAULT_FIRST = 10_000
#: each further level is this many times the one before
DEFAULT_FACTOR = 8
#: rows the first level's pass reads at most: of a larger scene every k-th
#: chunk (a spatially sorted store is sampled evenly in space)
QUICK_PASS_ROWS = 2_000_000


def first_level(source, first: int, budget: int, camera_centres: np.ndarray | None,
                rows: int = 65_536) -> SplatRows:
    """The first level: the ``min(first, budget)`` most important Gaussians of
    a quick pass over the scene (all of a scene that small)."""
    every = max(1, -(-int(source.n) // QUICK_PASS_ROWS))
    return select(source, min(first, budget), camera_centres, rows=rows, every=every)


def refinement_levels(full: SplatRows, first: SplatRows, budget: int, factor: int = DEFAULT_FACTOR) -> list[SplatRows]:
    """What follows ``first`` up to ``budget`` Gaussians in all: the most
    important of ``full`` (the budget's selection over the whole scene) that
    ``first`` does not hold, in levels of ``factor`` x ``first.n``,
    ``factor``^2 x ... rows, each ascending by row."""
    if factor < 2:
        raise ValueError(f"factor {factor}: each level must be larger than the one before")
    rest = full.where(~np.isin(full.index, first.index))
    room = max(0, budget - first.n)
    assert rest.score is not None, "the full selection carries its importance"
    order = np.argsort(-rest.score, kind="stable")[:room]  # most important first
    levels, start, size = [], 0, max(first.n, 1) * factor
    while start < len(order):
        levels.append(rest.where(np.sort(order[start:start + size])))
        start, size = start + size, size * factor
    return levels
