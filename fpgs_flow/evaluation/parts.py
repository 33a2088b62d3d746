"""A view set evaluated in parts: the methods' names, the split of pairs
and views into strided parts, and sums that add up over the parts into the
means of the whole set (NaN and inf skipped, as a mean of finite values)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

ORIGINAL, FPGS, BASELINE = "original", "fpgs", "baseline2d"

Part = tuple[int, int]
#: the whole set as one part
WHOLE: Part = (0, 1)


def of_part(items: Sequence[Any], part: Part) -> list[Any]:
    """Part ``(index, count)`` of ``items``: every count-th from the index-th
    (as the renders' view chunks are cut)."""
    index, count = part
    if not 0 <= index < count:
        raise ValueError(f"part {index} of {count}: give 0 <= index < count")
    return list(items[index::count])


def finite_sum(values: Sequence[float]) -> list[float]:
    """[sum, count] of the finite values (the parts of a NaN-skipping mean)."""
    f = [float(x) for x in values if np.isfinite(x)]
    return [float(np.sum(f)) if f else 0.0, len(f)]


def mean_of_sums(parts: Sequence[Sequence[float]]) -> float:
    """The mean of the finite values of all parts, from their :func:`finite_sum` values."""
    total, n = np.sum([p[0] for p in parts]), sum(int(p[1]) for p in parts)
    return float(total / n) if n else float("nan")
