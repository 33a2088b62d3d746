"""PlayCanvas's compressed .ply (what SuperSplat saves and the PlayCanvas
engine, SuperSplat, splat-transform and Spark read), written from store
fields in the order given, and read back for round trips.

Layout (binary little-endian .ply, three elements):

- ``chunk``: one per 256 consecutive Gaussians, 18 floats: the chunk's
  min and max of x y z, of the log scales, and of the colours
  ``dc * SH_C0 + 0.5`` (``min_x min_y min_z max_x max_y max_z
  min_scale_x .. max_scale_z min_r min_g min_b max_r max_g max_b``);
- ``vertex``: four uint per Gaussian: the position and the log scale each
  as 11, 10 and 11 bits of its place between the chunk's min and max
  (x in the top bits); the rotation as "smallest three" (2 bits for the
  index of the largest component of ``w x y z``, made positive, then the
  other three in that order, 10 bits each over +-sqrt(1/2)); the colour
  as r g b (8 bits each, over the chunk's range) and the alpha
  ``sigmoid(logit)`` in the low byte;
- ``sh`` (when the degree is above 0): one uchar per coefficient beyond
  DC, .ply order (channel-major), ``trunc((c / 8 + 0.5) * 256)``.

Unlike splat-transform's own writer, the Gaussians are not reordered: a
streamed LOD addresses them by offset within the file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

CHUNK = 256
SH_C0 = 0.28209479177387814
_CHUNK_PROPS = [f"{m}_{a}" for m in ("min", "max") for a in "xyz"] + \
               [f"{m}_scale_{a}" for m in ("min", "max") for a in "xyz"] + \
               [f"{m}_{c}" for m in ("min", "max") for c in "rgb"]
_VERTEX_PROPS = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]
#: log scales are clamped to this range (a zero scale, -inf, would spoil its chunk's range)
LOG_SCALE_RANGE = (-20.0, 20.0)
_SQRT_HALF = math.sqrt(0.5)
_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def _unorm(x: np.ndarray, bits: int) -> np.ndarray:
    t = (1 << bits) - 1
    return np.clip(np.floor(x * t + 0.5), 0, t).astype(np.uint32)


def _normalise(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``v`` (C, 256, 3) as 0..1 of each chunk's range (0 for a flat one)."""
    span = hi - lo
    return np.where(span[:, None] < 1e-5, 0.0, (v - lo[:, None]) / np.where(span < 1e-5, 1.0, span)[:, None])


def _pack_111011(t: np.ndarray) -> np.ndarray:
    return _unorm(t[..., 0], 11) << 21 | _unorm(t[..., 1], 10) << 11 | _unorm(t[..., 2], 11)


def _pack_rotations(quats: np.ndarray) -> np.ndarray:
    q = quats.astype(np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(norm > 1e-12, q / np.maximum(norm, 1e-300), np.array([1.0, 0.0, 0.0, 0.0]))  # zero: no rotation
    largest = np.argmax(np.abs(q), axis=-1)
    q = q * np.where(np.take_along_axis(q, largest[..., None], -1) < 0, -1.0, 1.0)
    rest = np.take_along_axis(q, _OTHERS[largest], -1) * _SQRT_HALF + 0.5
    out = largest.astype(np.uint32) << 30
    for i in range(3):
        out |= _unorm(rest[..., i], 10) << (20 - 10 * i)
    return out


def _pack_slab(fields: dict[str, np.ndarray], rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chunk floats (C, 18), packed words (len(rows), 4) and SH bytes of
    ``rows`` (a whole number of chunks, bar the last slab: padded with its
    last row, which the file leaves out)."""
    n = len(rows)
    chunks = -(-n // CHUNK)
    rows = np.concatenate([rows, np.full(chunks * CHUNK - n, rows[-1])])

    def blocks(name: str) -> np.ndarray:
        a = fields[name][rows]
        return a.astype(np.float64).reshape(chunks, CHUNK, *a.shape[1:])

    ranges = []
    packed = np.empty((chunks, CHUNK, 4), np.uint32)
    for i, v in enumerate((blocks("means"), np.clip(blocks("log_scales"), *LOG_SCALE_RANGE))):
        lo, hi = v.min(axis=1), v.max(axis=1)
        ranges.append((lo, hi))
        packed[..., 2 * i] = _pack_111011(_normalise(v, lo, hi))
    packed[..., 1] = _pack_rotations(blocks("quats"))
    colours = blocks("sh_dc") * SH_C0 + 0.5
    lo, hi = colours.min(axis=1), colours.max(axis=1)
    ranges.append((lo, hi))
    rgb = _normalise(colours, lo, hi)
    alpha = 1.0 / (1.0 + np.exp(-blocks("opacity_logits")))
    packed[..., 3] = _unorm(rgb[..., 0], 8) << 24 | _unorm(rgb[..., 1], 8) << 16 | _unorm(rgb[..., 2], 8) << 8 | \
        _unorm(alpha, 8)
    chunk_data = np.concatenate([np.concatenate(r, axis=1) for r in ranges], axis=1).astype("<f4")
    sh = fields["sh_rest"][rows[:n]]  # float32 is exact enough for a 1/32 step
    sh = np.clip(np.trunc((sh.transpose(0, 2, 1).reshape(n, -1) / 8.0 + 0.5) * 256.0), 0, 255).astype(np.uint8)
    return chunk_data, packed.reshape(-1, 4)[:n], sh


def write_compressed_ply(fields: dict[str, np.ndarray], path: str | Path, rows: np.ndarray | None = None,
                         slab: int = 64 * CHUNK) -> int:
    """Write store fields (means, quats w x y z, log_scales, opacity_logits,
    sh_dc, sh_rest (n, K, 3)), or their ``rows`` in that order, as a
    compressed .ply, ``slab`` rows packed at a time; the bytes written."""
    rows = np.arange(len(fields["means"])) if rows is None else np.asarray(rows)
    n = len(rows)
    if n == 0:
        raise ValueError("a compressed .ply needs at least one Gaussian")
    k = fields["sh_rest"].shape[1]
    if k not in (0, 3, 8, 15):
        raise ValueError(f"{k} SH coefficients beyond DC: a compressed .ply holds 0, 3, 8 or 15")
    slab = max(CHUNK, slab - slab % CHUNK)
    parts = [_pack_slab(fields, rows[i:i + slab]) for i in range(0, n, slab)]  # 61 bytes a Gaussian at degree 3
    header = ["ply", "format binary_little_endian 1.0", "comment written by fpgs-flow",
              f"element chunk {-(-n // CHUNK)}", *(f"property float {p}" for p in _CHUNK_PROPS), f"element vertex {n}",
              *(f"property uint {p}" for p in _VERTEX_PROPS)]
    if k:
        header += [f"element sh {n}", *(f"property uchar f_rest_{i}" for i in range(3 * k))]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\nend_header\n").encode("ascii"))
        for section in range(3 if k else 2):
            for part in parts:
                f.write(part[section].astype("<u4" if section == 1 else part[section].dtype, copy=False).tobytes())
        return f.tell()


def _unpack(v: np.ndarray, shift: int, bits: int) -> np.ndarray:
    return ((v >> shift) & ((1 << bits) - 1)) / float((1 << bits) - 1)


def read_compressed_ply(path: str | Path) -> dict[str, np.ndarray]:
    """A compressed .ply (the layout above, 18 chunk properties) decoded
    into store fields, as splat-transform decodes it."""
    path = Path(path)
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    lines = raw[:max(end, 0)].decode("ascii", "replace").splitlines()
    counts = {w[1]: int(w[2]) for w in (ln.split() for ln in lines) if len(w) == 3 and w[0] == "element"}
    props = [ln.split()[-1] for ln in lines if ln.startswith("property")]
    if end < 0 or lines[:1] != ["ply"] or props[:22] != _CHUNK_PROPS + _VERTEX_PROPS:
        raise UserInputError(f"{path}: not a compressed .ply with 18 chunk properties")
    n, chunks, k = counts["vertex"], counts["chunk"], counts.get("sh", 0) and (len(props) - 22) // 3
    if chunks != -(-n // CHUNK):
        raise UserInputError(f"{path}: {chunks} chunks for {n} Gaussians")
    body = end + len("end_header\n")
    need = chunks * 72 + n * 16 + n * 3 * k
    if len(raw) - body < need:
        raise UserInputError(f"{path}: truncated ({len(raw) - body} of {need} bytes after the header)")
    cd = np.frombuffer(raw, "<f4", chunks * 18, body).astype(np.float64).reshape(chunks, 18)[np.arange(n) // CHUNK]
    v = np.frombuffer(raw, "<u4", n * 4, body + chunks * 72).reshape(n, 4)

    def lerp(word: np.ndarray, lo: int) -> np.ndarray:
        t = np.stack([_unpack(word, 21, 11), _unpack(word, 11, 10), _unpack(word, 0, 11)], axis=1)
        return cd[:, lo:lo + 3] * (1 - t) + cd[:, lo + 3:lo + 6] * t

    rest = np.stack([(_unpack(v[:, 1], 20 - 10 * i, 10) - 0.5) / _SQRT_HALF for i in range(3)], axis=1)
    largest = (v[:, 1] >> 30).astype(np.int64)
    quats = np.empty((n, 4))
    np.put_along_axis(quats, _OTHERS[largest], rest, 1)
    np.put_along_axis(quats, largest[:, None], np.sqrt(np.maximum(0.0, 1 - (rest ** 2).sum(1)))[:, None], 1)
    rgb = np.stack([_unpack(v[:, 3], s, 8) for s in (24, 16, 8)], axis=1)
    alpha = _unpack(v[:, 3], 0, 8)
    with np.errstate(divide="ignore"):
        logits = -np.log(1.0 / alpha - 1.0)
    sh = np.zeros((n, 0, 3))
    if k:
        q = np.frombuffer(raw, np.uint8, n * 3 * k, body + chunks * 72 + n * 16).reshape(n, 3, k).astype(np.float64)
        sh = ((np.where(q == 0, 0.0, np.where(q == 255, 1.0, (q + 0.5) / 256.0)) - 0.5) * 8.0).transpose(0, 2, 1)
    return {"means": lerp(v[:, 0], 0), "quats": quats, "log_scales": lerp(v[:, 2], 6),
            "opacity_logits": logits, "sh_dc": ((cd[:, 12:15] * (1 - rgb) + cd[:, 15:18] * rgb) - 0.5) / SH_C0,
            "sh_rest": sh}
