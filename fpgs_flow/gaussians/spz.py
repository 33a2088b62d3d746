"""Niantic's ``.spz`` export (and a reader, for round trips), streamed
through the Gaussian store one field at a time.

Layout written (version 3, the gzip single-stream form every spz reader
reads; version 2 on request): a gzip stream holding a 16-byte little-endian
header ``magic u32 = 0x5053474e, version u32, count u32, sh_degree u8,
fractional_bits u8, flags u8, reserved u8``, then the attributes one after
the other, each for all Gaussians:

- positions: 3 x 24-bit signed fixed point (``fractional_bits`` of fraction);
- alphas: u8 of the activated opacity, ``round(sigmoid(logit) * 255)``;
- colours: u8 of the DC coefficient, ``round(dc * 0.15 * 255 + 127.5)`` (the
  format scales DC by 0.15 rather than SH_C0 to leave head room outside 0..1);
- scales: u8 of the log scale, ``round((log_s + 10) * 16)``;
- rotations: version 3, a u32 of the unit quaternion (x, y, z, w order) as
  "smallest three": 2 bits for the index of its largest component (made
  positive), then the other three, each a sign bit and 9 bits of
  ``|q| / sqrt(1/2)``; version 2, x y z as u8 ``q * 127.5 + 127.5`` with w >= 0;
- SH: u8 ``round(c * 128) + 128`` per coefficient beyond DC, coefficient-major
  and channel-minor (the store's ``sh_rest`` order), snapped to 5 bits for
  degree 1 and 4 bits for degrees 2-3 (zero kept exact), which is what lets
  gzip shrink them.

The store is in the INRIA 3DGS .ply frame (x right, y down, z forward); spz
stores right-up-back, so y and z flip: the position's y and z, the
quaternion's y and z, and every SH coefficient whose basis function is odd in
y + z. Readers that go back to the .ply frame (splat-transform, Niantic's
own tools with RDF) undo exactly that.
"""

from __future__ import annotations

import contextlib
import gzip
import math
import struct
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from fpgs_flow.errors import UserInputError

from .layout import DEFAULT_CHUNK_ROWS, num_sh_rest
from .store import GaussianStore

SPZ_MAGIC = 0x5053474E
#: the format's scale of the SH DC coefficient into the u8 colour
COLOR_SCALE = 0.15
_HEADER = struct.Struct("<IIIBBBB")
#: fixed-point positions: the most fraction kept, and the least accepted
MAX_FRACTIONAL_BITS, MIN_FRACTIONAL_BITS = 12, 4
_SQRT_HALF = math.sqrt(0.5)
_FLIP_XYZ = np.array([1.0, -1.0, -1.0], np.float32)  # .ply frame <-> spz's right-up-back
#: sign of each SH coefficient 1..15 (3DGS order) under y, z -> -y, -z:
#: odd in y + z flips (degree 1: y, z, x; degree 2: xy, yz, zz, xz, xx-yy; ...)
_FLIP_SH = np.array([-1, -1, 1, -1, 1, 1, -1, 1, -1, 1, -1, -1, 1, -1, 1], np.float32)
#: the three indices that are not the largest one, for each largest index
_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
_VERSIONS = (2, 3)
_LEGACY_READ_VERSIONS = (2, 3)


@dataclass
class SpzExport:
    """What :func:`export_spz` wrote."""

    n: int
    sh_degree: int
    version: int
    fractional_bits: int
    #: values outside what the format holds, clamped: field -> Gaussians affected
    clamped: dict[str, int] = field(default_factory=dict)


def fractional_bits_for(max_abs: float) -> int:
    """The most fractional bits (at most 12, 0.24 mm) whose 24-bit range
    still holds a coordinate of magnitude ``max_abs``; ValueError past the
    format's coarsest (4 bits, +-524 km)."""
    bits = MAX_FRACTIONAL_BITS
    while bits >= MIN_FRACTIONAL_BITS:
        if round(max_abs * (1 << bits)) <= (1 << 23) - 1:
            return bits
        bits -= 1
    raise ValueError(f"positions reach {max_abs:.4g}: beyond the +-{2 ** (23 - MIN_FRACTIONAL_BITS):.0f} a .spz holds")


def _round(x: np.ndarray) -> np.ndarray:
    """Round half away from zero, as the format's reference packer (not
    numpy's half to even): the same bytes for values on a tie."""
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def _u8(x: np.ndarray) -> tuple[np.ndarray, int]:
    """Round to u8, clamping; also the number of rows that needed clamping."""
    r = _round(x)
    out_of_range = (r < 0) | (r > 255)
    rows = int(out_of_range.reshape(len(x), -1).any(axis=1).sum()) if x.size else 0
    return np.clip(r, 0, 255).astype(np.uint8), rows


def _pack_positions(means: np.ndarray, bits: int) -> np.ndarray:
    fixed = _round(means.astype(np.float64) * _FLIP_XYZ * (1 << bits)).astype("<i4")
    return np.ascontiguousarray(fixed.reshape(-1, 1).view(np.uint8)[:, :3])


def _unit_xyzw(quats: np.ndarray) -> np.ndarray:
    """The store's w x y z quaternions as unit x y z w in spz's frame; a
    zero quaternion (no rotation given) becomes the identity."""
    q = quats.astype(np.float64)[:, [1, 2, 3, 0]]
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 1e-12, q / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 0.0, 1.0]))
    q[:, :3] *= _FLIP_XYZ
    return q


def _pack_rotations(quats: np.ndarray, version: int) -> np.ndarray:
    q = _unit_xyzw(quats)
    if version == 2:  # x y z with w made non-negative; w is rebuilt from the norm
        q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)
        return _u8(q[:, :3] * 127.5 + 127.5)[0]
    largest = np.argmax(np.abs(q), axis=1)
    rows = np.arange(len(q))
    negate = q[rows, largest] < 0  # -q is the same rotation: make the largest positive
    comp = largest.astype(np.uint32)
    for j in range(3):
        v = q[rows, _OTHERS[largest, j]]
        sign = ((v < 0) ^ negate).astype(np.uint32)
        mag = np.minimum(np.floor(511.0 * np.abs(v) / _SQRT_HALF + 0.5), 511).astype(np.uint32)
        comp = (comp << np.uint32(10)) | (sign << np.uint32(9)) | mag
    return comp.astype("<u4").reshape(-1, 1).view(np.uint8)


def _pack_sh(sh_rest: np.ndarray, sh1_bits: int, rest_bits: int) -> tuple[np.ndarray, int]:
    n, k, _ = sh_rest.shape
    v = sh_rest.astype(np.float64) * _FLIP_SH[:k, None]
    q = _round(v * 128.0) + 128.0
    clamped = _u8(q)[1]  # outside -1..127/128; snapping 255 up to 256 below is no clamp
    bucket = np.where(np.arange(k) < 3, 1 << (8 - sh1_bits), 1 << (8 - rest_bits))[None, :, None]
    q = np.floor((q + bucket // 2) / bucket) * bucket  # bucket centres; 128 (zero) is one
    return _u8(q)[0].reshape(n, 3 * k), clamped


class _BackgroundGzip:
    """One gzip stream, compressed and written by a worker thread while the
    caller packs the next block (zlib lets go of the GIL); one block in
    flight, so the order is kept and memory stays at two blocks."""

    def __init__(self, raw: IO[bytes], level: int) -> None:
        self._raw = raw
        self._z = zlib.compressobj(level, zlib.DEFLATED, 31)  # wbits 31: a gzip header, time stamp 0
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spz-gzip")
        self._pending: Future[None] | None = None

    def _compress(self, data: bytes) -> None:
        self._raw.write(self._z.compress(data))

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()  # a write error surfaces here

    def write(self, data: bytes) -> None:
        self._wait()
        self._pending = self._pool.submit(self._compress, data)

    def __enter__(self) -> _BackgroundGzip:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        try:
            if exc_type is None:
                self._wait()
                self._raw.write(self._z.flush())
            else:  # the caller's error is the one to report
                with contextlib.suppress(Exception):
                    self._wait()
        finally:
            self._pool.shutdown(wait=True)


def _check_finite(values: np.ndarray, name: str, start: int, store: GaussianStore) -> None:
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        raise UserInputError(f"{store.path}: {name} of Gaussian {start + int(np.argmax(bad))} is not finite")


def export_spz(store: GaussianStore | str | Path, path: str | Path, version: int = 3,
               fractional_bits: int | None = None, sh1_bits: int = 5, sh_rest_bits: int = 4,
               rows: int = DEFAULT_CHUNK_ROWS, compresslevel: int = 6) -> SpzExport:
    """Write a store as a ``.spz`` with its SH degree as stored. Reads each
    field once (the file is attribute-major), one block of ``rows`` at a
    time, plus the positions once more for their extent; ``fractional_bits``
    None picks the finest that holds it. Values beyond the format (log
    scales outside -10..5.9, SH beyond +-1, DC colours far outside 0..1)
    are clamped and counted in the result; a non-finite value is an error."""
    if version not in _VERSIONS:
        raise ValueError(f"spz version {version}: only {', '.join(map(str, _VERSIONS))} are written")
    if not (1 <= sh1_bits <= 8 and 1 <= sh_rest_bits <= 8):
        raise ValueError(f"SH bits must be 1..8, got {sh1_bits} and {sh_rest_bits}")
    if not isinstance(store, GaussianStore):
        store = GaussianStore.open(store)
    max_abs = 0.0
    for start, _, c in store.iter_chunks(["means"], rows):
        _check_finite(c["means"], "means", start, store)
        if len(c["means"]):
            max_abs = max(max_abs, float(np.abs(c["means"]).max()))
    if fractional_bits is None:
        try:
            fractional_bits = fractional_bits_for(max_abs)
        except ValueError as exc:
            raise UserInputError(f"{store.path}: {exc}") from None
    elif not MIN_FRACTIONAL_BITS <= fractional_bits <= 23 or round(max_abs * (1 << fractional_bits)) > (1 << 23) - 1:
        raise UserInputError(f"{store.path}: fractional_bits {fractional_bits} do not hold positions up to {max_abs:.4g}")
    clamped: dict[str, int] = {}

    def count(name: str, k: int) -> None:
        if k:
            clamped[name] = clamped.get(name, 0) + k

    with open(path, "wb") as raw, _BackgroundGzip(raw, compresslevel) as f:
        f.write(_HEADER.pack(SPZ_MAGIC, version, store.n, store.sh_degree, fractional_bits, 0, 0))
        for start, _, c in store.iter_chunks(["means"], rows):
            f.write(_pack_positions(c["means"], fractional_bits).tobytes())
        for start, _, c in store.iter_chunks(["opacity_logits"], rows):
            _check_finite(c["opacity_logits"], "opacity_logits", start, store)
            alpha = 1.0 / (1.0 + np.exp(-c["opacity_logits"].astype(np.float64)))
            f.write(_u8(alpha * 255.0)[0].tobytes())
        for start, _, c in store.iter_chunks(["sh_dc"], rows):
            _check_finite(c["sh_dc"], "sh_dc", start, store)
            packed, k = _u8(c["sh_dc"].astype(np.float64) * (COLOR_SCALE * 255.0) + 127.5)
            count("sh_dc", k)
            f.write(packed.tobytes())
        for start, _, c in store.iter_chunks(["log_scales"], rows):
            _check_finite(c["log_scales"], "log_scales", start, store)
            packed, k = _u8((c["log_scales"].astype(np.float64) + 10.0) * 16.0)
            count("log_scales", k)
            f.write(packed.tobytes())
        for start, _, c in store.iter_chunks(["quats"], rows):
            _check_finite(c["quats"], "quats", start, store)
            f.write(_pack_rotations(c["quats"], version).tobytes())
        if num_sh_rest(store.sh_degree):
            for start, _, c in store.iter_chunks(["sh_rest"], rows):
                _check_finite(c["sh_rest"], "sh_rest", start, store)
                packed, k = _pack_sh(c["sh_rest"], sh1_bits, sh_rest_bits)
                count("sh_rest", k)
                f.write(packed.tobytes())
    return SpzExport(store.n, store.sh_degree, version, fractional_bits, clamped)


# ---------------------------------------------------------------------------- reading


@dataclass
class SpzScene:
    """A ``.spz`` decoded into the store's fields (the .ply frame): means,
    quats (w x y z, unit), log_scales, opacity_logits, sh_dc, sh_rest."""

    version: int
    sh_degree: int
    fractional_bits: int
    flags: int
    fields: dict[str, np.ndarray]

    @property
    def n(self) -> int:
        return int(self.fields["means"].shape[0])


def _read_exact(f: IO[bytes], nbytes: int, what: str, path: Path) -> np.ndarray:
    data = f.read(nbytes)
    if len(data) != nbytes:
        raise UserInputError(f"{path}: truncated in its {what} ({len(data)} of {nbytes} bytes)")
    return np.frombuffer(data, np.uint8)


def _decode(sections: dict[str, np.ndarray], n: int, degree: int, bits: int, version: int) -> dict[str, np.ndarray]:
    pos = sections["positions"].reshape(n, 3, 3).astype(np.int32)
    fixed = pos[..., 0] | (pos[..., 1] << 8) | (pos[..., 2] << 16)
    fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
    means = (fixed.astype(np.float64) / (1 << bits) * _FLIP_XYZ).astype(np.float32)
    # an alpha of 0 or 255 would be an infinite logit: half a step inside instead
    alpha = np.clip(sections["alphas"].astype(np.float64) / 255.0, 0.5 / 255.0, 254.5 / 255.0)
    rot = sections["rotations"]
    if version >= 3:
        comp = rot.reshape(n, 4).copy().view("<u4").reshape(n).astype(np.uint64)
        largest = (comp >> np.uint64(30)).astype(np.int64)
        q = np.zeros((n, 4))
        rows = np.arange(n)
        for j in (2, 1, 0):  # the last written component sits in the lowest bits
            mag = (comp & np.uint64(511)).astype(np.float64)
            sign = np.where((comp >> np.uint64(9)) & np.uint64(1), -1.0, 1.0)
            q[rows, _OTHERS[largest, j]] = sign * _SQRT_HALF * mag / 511.0
            comp = comp >> np.uint64(10)
        q[rows, largest] = np.sqrt(np.maximum(0.0, 1.0 - (q ** 2).sum(axis=1)))
    else:
        xyz = rot.reshape(n, 3).astype(np.float64) / 127.5 - 1.0
        q = np.concatenate([xyz, np.sqrt(np.maximum(0.0, 1.0 - (xyz ** 2).sum(axis=1)))[:, None]], axis=1)
    q[:, :3] *= _FLIP_XYZ
    k = num_sh_rest(degree)
    sh = (sections["sh"].reshape(n, k, 3).astype(np.float32) - 128.0) / 128.0 * _FLIP_SH[:k, None]
    return {
        "means": means,
        "quats": q[:, [3, 0, 1, 2]].astype(np.float32),
        "log_scales": (sections["scales"].reshape(n, 3).astype(np.float32) / 16.0 - 10.0),
        "opacity_logits": np.log(alpha / (1.0 - alpha)).astype(np.float32),
        "sh_dc": ((sections["colors"].reshape(n, 3).astype(np.float32) / 255.0 - 0.5) / COLOR_SCALE),
        "sh_rest": sh.astype(np.float32),
    }


def _sizes(n: int, k: int, version: int) -> list[tuple[str, int]]:
    """The attribute sections in file order and their sizes in bytes."""
    return [("positions", 9 * n), ("alphas", n), ("colors", 3 * n), ("scales", 3 * n),
            ("rotations", (4 if version >= 3 else 3) * n), ("sh", 3 * k * n)]


def read_spz(path: str | Path) -> SpzScene:
    """Decode a ``.spz``: versions 2 and 3 (gzip), and version 4 (zstd
    streams, Niantic's and splat-transform's current default) where the
    ``zstandard`` package is installed. Bad files raise UserInputError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"spz file not found: {path}")
    with open(path, "rb") as raw:
        lead = raw.read(4)
        raw.seek(0)
        if lead[:2] == b"\x1f\x8b":
            return _read_legacy(raw, path)
        if lead == struct.pack("<I", SPZ_MAGIC):
            return _read_v4(raw.read(), path)
    raise UserInputError(f"{path}: not a .spz file (neither gzip nor an NGSP header)")


def _check_header(path: Path, magic: int, version: int, degree: int, bits: int, versions: tuple[int, ...]) -> None:
    if magic != SPZ_MAGIC:
        raise UserInputError(f"{path}: not a .spz file (magic {magic:#010x})")
    if version not in versions:
        raise UserInputError(f"{path}: spz version {version} is not read (only {', '.join(map(str, versions))})")
    if not 0 <= degree <= 3:
        raise UserInputError(f"{path}: SH degree {degree}; a Gaussian store holds degrees 0..3")
    if not 0 <= bits <= 23:
        raise UserInputError(f"{path}: {bits} fractional bits do not fit 24-bit positions")


def _read_legacy(raw: IO[bytes], path: Path) -> SpzScene:
    try:
        with gzip.GzipFile(fileobj=raw, mode="rb") as f:
            head = f.read(_HEADER.size)
            if len(head) != _HEADER.size:
                raise UserInputError(f"{path}: truncated header")
            magic, version, n, degree, bits, flags, _ = _HEADER.unpack(head)
            _check_header(path, magic, version, degree, bits, _LEGACY_READ_VERSIONS)
            sections = {name: _read_exact(f, size, name, path)
                        for name, size in _sizes(n, num_sh_rest(degree), version)}
            if f.read(1):
                raise UserInputError(f"{path}: bytes past the {n} Gaussians its header gives")
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise UserInputError(f"{path}: not a readable gzip stream ({exc})") from None
    return SpzScene(version, degree, bits, flags, _decode(sections, n, degree, bits, version))


def _read_v4(data: bytes, path: Path) -> SpzScene:
    if len(data) < 32:
        raise UserInputError(f"{path}: truncated header")
    magic, version, n, degree, bits, flags, streams, toc = struct.unpack_from("<IIIBBBBI", data)
    _check_header(path, magic, version, degree, bits, (4,))
    try:
        import zstandard
    except ImportError:
        raise UserInputError(f"{path}: a version 4 .spz (zstd) needs the zstandard package") from None
    wanted = [(name, size) for name, size in _sizes(n, num_sh_rest(degree), version) if size]
    if streams != len(wanted) or toc < 32 or toc + 16 * streams > len(data):
        raise UserInputError(f"{path}: {streams} streams at byte {toc}; {len(wanted)} expected")
    sections = {name: np.zeros(0, np.uint8) for name, _ in _sizes(n, num_sh_rest(degree), version)}
    offset = toc + 16 * streams
    decompressor = zstandard.ZstdDecompressor()
    for i, (name, size) in enumerate(wanted):
        compressed, uncompressed = struct.unpack_from("<QQ", data, toc + 16 * i)
        if uncompressed != size or offset + compressed > len(data):
            raise UserInputError(f"{path}: stream {i} ({name}) is {uncompressed} bytes, {size} expected")
        try:
            sections[name] = np.frombuffer(decompressor.decompress(data[offset:offset + compressed],
                                                                   max_output_size=size), np.uint8)
        except zstandard.ZstdError as exc:
            raise UserInputError(f"{path}: stream {i} ({name}) does not decompress ({exc})") from None
        if sections[name].size != size:
            raise UserInputError(f"{path}: stream {i} ({name}) is {sections[name].size} bytes, {size} expected")
        offset += compressed
    return SpzScene(version, degree, bits, flags, _decode(sections, n, degree, bits, version))
