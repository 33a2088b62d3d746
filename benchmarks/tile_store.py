"""A bigger city from a smaller scene, for the viewer and scale benchmarks:
a Gaussian store tiled COLUMNS x ROWS on the ground plane (x, y), each tile
the scene moved by its extent (1st-99th percentile of the means) + 10 %.
Memory: the source store once (it is the small one).

    python benchmarks/tile_store.py SRC_STORE OUT_STORE [--columns 5 --rows 2]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from fpgs_flow.gaussians.store import GaussianStore


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src")
    ap.add_argument("out")
    ap.add_argument("--columns", type=int, default=5)
    ap.add_argument("--rows", type=int, default=2)
    a = ap.parse_args()
    src = GaussianStore.open(a.src)
    d = src.read()
    lo, hi = np.percentile(d["means"], 1, axis=0), np.percentile(d["means"], 99, axis=0)
    step = (hi - lo) * 1.1
    tiles = a.columns * a.rows
    dst = GaussianStore.create(a.out, tiles * src.n, sh_degree=src.sh_degree, latent_dim=src.latent_dim)
    for k in range(tiles):
        shift = np.array([(k % a.columns) * step[0], (k // a.columns) * step[1], 0.0], np.float32)
        dst.write_rows(k * src.n, {f: (v + shift if f == "means" else v) for f, v in d.items() if f in dst.fields})
    print(json.dumps({"source": src.n, "tiles": tiles, "gaussians": dst.n}))


if __name__ == "__main__":
    main()
