"""Streaming writer of the standard 3DGS .ply (INRIA ``save_ply`` layout).

Writes chunk by chunk so a 10M-Gaussian scene never sits in memory. Layout:
float32 x y z nx ny nz f_dc_0..2 f_rest_* (channel-major) opacity scale_0..2
rot_0..3, raw (pre-activation) values, binary little endian.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np


def ply_property_names(num_rest: int) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * num_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


def chunk_to_ply_rows(chunk: Mapping[str, np.ndarray]) -> np.ndarray:
    """(n, P) float32 rows of one chunk of store fields."""
    n = chunk["means"].shape[0]
    rest = chunk["sh_rest"]  # (n, K, 3) -> channel-major (n, 3*K)
    rest_cm = np.transpose(rest, (0, 2, 1)).reshape(n, -1)
    return np.concatenate(
        [chunk["means"], np.zeros((n, 3), np.float32), chunk["sh_dc"], rest_cm,
         chunk["opacity_logits"].reshape(n, 1), chunk["log_scales"], chunk["quats"]],
        axis=1,
    ).astype("<f4", copy=False)


def write_ply_stream(path: str | Path, n: int, num_rest: int, chunks: Iterable[Mapping[str, np.ndarray]]) -> None:
    """Write ``n`` Gaussians given as an iterable of field chunks."""
    names = ply_property_names(num_rest)
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
    header += "".join(f"property float {p}\n" for p in names) + "end_header\n"
    written = 0
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        for chunk in chunks:
            rows = chunk_to_ply_rows(chunk)
            if rows.shape[1] != len(names):
                raise ValueError(f"{path}: chunk has {rows.shape[1]} properties, header says {len(names)}")
            f.write(np.ascontiguousarray(rows).tobytes())
            written += rows.shape[0]
    if written != n:
        raise ValueError(f"{path}: wrote {written} Gaussians, header says {n}")
