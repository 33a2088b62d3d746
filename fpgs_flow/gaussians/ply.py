"""Standard 3DGS ``.ply`` import/export (INRIA layout) and gsplat/antimatter15
``.splat`` export, streamed through the Gaussian store in chunks.

PLY layout written (binary little endian, all float32, one ``vertex``
element): ``x y z nx ny nz f_dc_0..2 f_rest_0..(3K-1) opacity scale_0..2
rot_0..3`` with raw (pre-activation) values; ``f_rest`` is channel-major
(``f_rest_{c*K + k-1}`` is coefficient k of channel c). Reading goes by
property name, so files with or without ``nx ny nz`` (gsplat's exporter) and
with any SH degree 0..3 are accepted; other properties are ignored, except an
integer ``instance_id`` (the 4D scene format, :mod:`fpgs_flow.dynamic.scene_ply`):
the writers append it as ``property int instance_id`` when asked, and the
importer reads it into the store's ``instance_id`` field.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

from .layout import DEFAULT_CHUNK_ROWS, SH_C0, num_sh_rest
from .ply_checks import ValueScan, check_body_size, check_values, store_columns
from .store import GaussianStore

_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]


def ply_property_names(sh_degree: int, normals: bool = True) -> list[str]:
    """INRIA property order for an SH degree."""
    k = num_sh_rest(sh_degree)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else []) + ["f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * k)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


def _chunk_to_records(chunk: dict[str, np.ndarray], names: list[str]) -> np.ndarray:
    """(n, P) float32 rows in ``names`` order: the bytes of the vertex
    element (every property is a float32), built column block by column block."""
    n = chunk["means"].shape[0]
    rest = chunk["sh_rest"]  # (n, K, 3) -> channel-major (n, 3K)
    parts = [chunk["means"]]
    if "nx" in names:  # the chunk's normals where it has them (surfel discs), else zeros as INRIA's
        parts.append(chunk["normals"] if chunk.get("normals") is not None else np.zeros((n, 3), np.float32))
    parts += [chunk["sh_dc"], np.transpose(rest, (0, 2, 1)).reshape(n, -1),
              chunk["opacity_logits"].reshape(n, 1), chunk["log_scales"], chunk["quats"]]
    rows = np.concatenate(parts, axis=1).astype("<f4", copy=False)
    if rows.shape[1] != len(names):
        raise UserInputError(f"chunk gives {rows.shape[1]} properties, the header names {len(names)}")
    return np.ascontiguousarray(rows)


def ply_header(n: int, names: list[str], instance_ids: bool = False) -> bytes:
    """The header of a binary little-endian .ply of ``n`` float32 vertices
    (with ``instance_ids``, followed by an int32 ``instance_id``)."""
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property float {name}" for name in names]
    lines += ["property int instance_id"] if instance_ids else []
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def _vertex_bytes(rows: np.ndarray, instance_ids: np.ndarray | None) -> bytes:
    """The body bytes of float rows, each followed by its int32 instance id when given."""
    if instance_ids is None:
        return rows.tobytes()
    rec = np.empty(len(rows), np.dtype([("f", "<f4", (rows.shape[1],)), ("instance_id", "<i4")]))
    rec["f"], rec["instance_id"] = rows, instance_ids
    return rec.tobytes()


def export_ply(store: GaussianStore | str | Path, path: str | Path, normals: bool = True,
               rows: int = DEFAULT_CHUNK_ROWS, instance_ids: bool = False) -> int:
    """Stream a store to a binary INRIA .ply (``instance_ids``: with the
    store's ``instance_id`` as an int property); returns the number of rows."""
    if not isinstance(store, GaussianStore):
        store = GaussianStore.open(store)
    names = ply_property_names(store.sh_degree, normals)
    fields = ["means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats"]
    fields += ["instance_id"] if instance_ids else []
    scan = ValueScan()
    with open(path, "wb") as f:
        f.write(ply_header(store.n, names, instance_ids))
        for _, _, chunk in store.iter_chunks(fields, rows):
            scan.add(store_columns(chunk))
            if scan.ok:  # past a bad row only counting goes on, to name them all
                f.write(_vertex_bytes(_chunk_to_records(chunk, names), chunk.get("instance_id")))
    if not scan.ok:
        Path(path).unlink()  # what this call wrote, a .ply fpgs-flow could not import again
        raise UserInputError(scan.message(f"{store.path}: not exported as a .ply"))
    return store.n


def write_tensors_ply(gaussians, path: str | Path, rows: int = DEFAULT_CHUNK_ROWS, normals=None,
                      instance_ids: bool = False) -> int:
    """Write Gaussian tensors as a binary INRIA .ply (the bytes
    :func:`export_ply` writes for the same rows), converted ``rows`` at a
    time; ``normals`` (N, 3) fill ``nx ny nz`` (zeros without);
    ``instance_ids``: with ``gaussians.instance_ids`` (-1 where None) as an
    int property. Returns the number of rows."""
    return write_tensor_parts_ply([gaussians], path, gaussians.n, gaussians.sh_degree, rows, normals, instance_ids)


def write_tensor_parts_ply(parts: Iterable, path: str | Path, n: int, sh_degree: int,
                           rows: int = DEFAULT_CHUNK_ROWS, normals=None, instance_ids: bool = False) -> int:
    """:func:`write_tensors_ply` of the rows of several GaussianTensors, one
    after the other, ``n`` in all (the header's count, before the first
    part), each part taken when the one before is written: a scene streamed
    from a store is never held whole. ``normals`` (n, 3) run over all parts."""
    names = ply_property_names(sh_degree, True)

    def a(x, start: int, stop: int) -> np.ndarray:
        return x[start:stop].detach().cpu().float().numpy()

    scan, done = ValueScan(), 0
    with open(path, "wb") as f:
        f.write(ply_header(n, names, instance_ids))
        for g in parts:
            if g.sh_degree != sh_degree:
                raise UserInputError(f"{path}: a part of SH degree {g.sh_degree} in a .ply of degree {sh_degree}")
            ids = None
            if instance_ids:
                ids = (g.instance_ids.detach().cpu().numpy().astype(np.int32) if g.instance_ids is not None
                       else np.full(g.n, -1, np.int32))
            for start in range(0, g.n, rows):
                stop = min(start + rows, g.n)
                chunk = {"means": a(g.means, start, stop), "sh_dc": a(g.sh[:, 0, :], start, stop),
                         "sh_rest": a(g.sh[:, 1:, :], start, stop), "opacity_logits": a(g.opacity_logits, start, stop),
                         "log_scales": a(g.log_scales, start, stop), "quats": a(g.quats, start, stop),
                         "normals": None if normals is None else a(normals, done + start, done + stop)}
                scan.add(store_columns(chunk))
                if scan.ok:
                    f.write(_vertex_bytes(_chunk_to_records(chunk, names), None if ids is None else ids[start:stop]))
            done += g.n
    if not scan.ok or done != n:
        Path(path).unlink()
        raise UserInputError(scan.message(f"cannot write {path}") if not scan.ok
                             else f"cannot write {path}: {done} rows given for a header of {n}")
    return n


def _read_ply_header(f) -> tuple[int, list[str]]:  # type: ignore[no-untyped-def]
    """(vertex count, property names) of a binary little-endian all-float32
    vertex-only .ply written by :func:`export_ply`; the file is left just past
    the header. ValueError for any other layout."""
    first = f.readline()
    if first.strip() != b"ply":
        raise UserInputError("not a .ply file")
    n, names = None, []
    while True:
        line = f.readline()
        if not line:
            raise UserInputError("no end_header")
        words = line.decode("ascii", "replace").split()
        if words == ["end_header"]:
            break
        if words[:1] == ["format"] and words[1:2] != ["binary_little_endian"]:
            raise UserInputError(f"format {words[1:2]} is not binary_little_endian")
        if words[:1] == ["element"]:
            if words[1] != "vertex" or n is not None:
                raise UserInputError(f"element {words[1]!r}: only one vertex element is supported")
            n = int(words[2])
        if words[:1] == ["property"]:
            if words[1] != "float":
                raise UserInputError(f"property {words[-1]} is {words[1]}, not float")
            names.append(words[2])
    if n is None:
        raise UserInputError("no vertex element")
    return n, names


class TemplatePlyWriter:
    """Writes a .ply by copying ``template`` (the .ply of the store the new
    colours belong to) and replacing only its ``f_dc`` columns (and zeroing
    ``f_rest`` when asked), rows in order, as they are computed.

    The result is byte for byte what :func:`export_ply` writes when only the
    colours changed, as after stylisation, at the cost of one sequential copy
    instead of reading every field back; written during the computation, the
    new colours need not be read back either. ValueError when the template does not
    match: its header on opening, its positions row by row (``path`` is
    then incomplete). Use as a context manager; :meth:`close` checks that
    every row was written."""

    def __init__(self, template: str | Path, path: str | Path, n: int, sh_degree: int,
                 zero_sh_rest: bool = False) -> None:
        self.template, self.n = Path(template), n
        self._src = open(template, "rb")
        try:
            count, names = _read_ply_header(self._src)
            if count != n:
                raise UserInputError(f"{template}: {count} vertices, the store has {n}")
            if names not in (ply_property_names(sh_degree, True), ply_property_names(sh_degree, False)):
                raise UserInputError(f"{template}: properties do not match an SH degree {sh_degree} 3DGS layout")
            header_bytes = self._src.tell()
            self._src.seek(0)
            self._dst = open(path, "wb")
        except BaseException:
            self._src.close()
            raise
        self._dst.write(self._src.read(header_bytes))
        self._width = len(names)
        self._dc = names.index("f_dc_0")
        rest = [i for i, nm in enumerate(names) if nm.startswith("f_rest_")]
        self._rest = (rest[0], rest[-1] + 1) if (zero_sh_rest and rest) else None
        self._buffer = np.empty(0, dtype="<f4")  # reused: no fresh pages per chunk
        self.written = 0

    def write_rows(self, sh_dc: np.ndarray, means: np.ndarray) -> None:
        """The next rows: their new SH DC (m, 3) and, to check the template
        against, their positions (m, 3)."""
        m = sh_dc.shape[0]
        scan = ValueScan()
        scan.add({"sh_dc": sh_dc})
        if not scan.ok:
            raise UserInputError(scan.message(f"new colours for {self.template.name} from row {self.written}"))
        if self._buffer.size < m * self._width:
            self._buffer = np.empty(m * self._width, dtype="<f4")
        block = self._buffer[: m * self._width]
        if self._src.readinto(memoryview(block).cast("B")) != block.nbytes:
            raise UserInputError(f"{self.template}: truncated at vertex {self.written}")
        block = block.reshape(m, self._width)
        if not np.array_equal(block[:, :3], means):  # the template is of another scene
            raise UserInputError(f"{self.template}: positions differ from the store's from vertex {self.written} on")
        block[:, self._dc:self._dc + 3] = sh_dc
        if self._rest is not None:
            block[:, self._rest[0]:self._rest[1]] = 0.0
        self._dst.write(memoryview(block).cast("B"))  # no copy of the chunk
        self.written += m

    def close(self) -> None:
        self._src.close()
        self._dst.close()

    def __enter__(self) -> TemplatePlyWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        self.close()
        if exc_type is None and self.written != self.n:
            raise UserInputError(f"{self.template}: {self.written} of {self.n} rows written")


def export_ply_from_template(template: str | Path, store: GaussianStore | str | Path, path: str | Path,
                             zero_sh_rest: bool = False, rows: int = DEFAULT_CHUNK_ROWS) -> int:
    """Write ``store`` as a .ply from ``template``, its ancestor's .ply,
    replacing only the colours (see :class:`TemplatePlyWriter`)."""
    if not isinstance(store, GaussianStore):
        store = GaussianStore.open(store)
    with TemplatePlyWriter(template, path, store.n, store.sh_degree, zero_sh_rest) as writer:
        for _, _, chunk in store.iter_chunks(["sh_dc", "means"], rows):
            writer.write_rows(chunk["sh_dc"], chunk["means"])
    return store.n


def import_ply(path: str | Path, out: str | Path, rows: int = DEFAULT_CHUNK_ROWS,
               chunk_rows: int = DEFAULT_CHUNK_ROWS,
               transform: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None) -> GaussianStore:
    """Read a 3DGS .ply (memory-mapped when binary) into a new store.
    ``transform`` maps each block of rows (store fields) before it is
    written, e.g. into another frame (:mod:`fpgs_flow.gaussians.importers`)."""
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ply file not found: {path}")
    try:
        ply = PlyData.read(str(path), mmap="r")
    except Exception as exc:
        raise UserInputError(f"{path}: not a readable .ply file ({exc})") from exc
    if "vertex" not in [e.name for e in ply.elements]:
        raise UserInputError(f"{path}: no 'vertex' element")
    vert = ply["vertex"].data
    props = set(vert.dtype.names or ())
    missing = [p for p in _REQUIRED if p not in props]
    if missing and "packed_position" in props:
        raise UserInputError(f"{path}: a compressed .ply (SuperSplat / gsplat ply_compressed); export an uncompressed 3DGS .ply")
    if missing:
        raise UserInputError(f"{path}: not a 3DGS .ply, missing vertex properties: {', '.join(missing)}")
    n_rest = sum(1 for p in props if p.startswith("f_rest_"))
    degree = {0: 0, 9: 1, 24: 2, 45: 3}.get(n_rest)
    if degree is None:
        raise UserInputError(f"{path}: {n_rest} f_rest_* properties do not match an SH degree 0..3 (0, 9, 24 or 45)")
    missing_rest = [f"f_rest_{i}" for i in range(n_rest) if f"f_rest_{i}" not in props]
    if missing_rest:
        raise UserInputError(f"{path}: f_rest_* properties are not numbered 0..{n_rest - 1} (missing {missing_rest[0]})")
    k = num_sh_rest(degree)
    n = len(vert)
    check_body_size(path, ply)
    used = _REQUIRED + [f"f_rest_{i}" for i in range(n_rest)]
    check_values(path, ply, vert, used, max(rows, 1))  # before anything is written
    instances = _instance_ids(path, vert) if "instance_id" in props else None
    attrs = {"source": path.name, **({"instance_ids": instances} if instances is not None else {})}
    store = GaussianStore.create(out, n, sh_degree=degree, chunk_rows=chunk_rows, attrs=attrs)

    def col(block: np.ndarray, names: list[str]) -> np.ndarray:
        return np.stack([np.asarray(block[nm], dtype=np.float32) for nm in names], axis=1)

    step = max(rows, store.shard_rows)  # whole shards per write
    for start in range(0, n, step):
        block = vert[start:start + step]
        m = len(block)
        rest = col(block, [f"f_rest_{i}" for i in range(3 * k)]) if k else np.zeros((m, 0), np.float32)
        fields = {
            "means": col(block, ["x", "y", "z"]),
            "sh_dc": col(block, ["f_dc_0", "f_dc_1", "f_dc_2"]),
            "sh_rest": np.transpose(rest.reshape(m, 3, k), (0, 2, 1)),
            "opacity_logits": np.asarray(block["opacity"], dtype=np.float32),
            "log_scales": col(block, ["scale_0", "scale_1", "scale_2"]),
            "quats": col(block, ["rot_0", "rot_1", "rot_2", "rot_3"]),
        }
        if instances is not None:
            fields["instance_id"] = np.asarray(block["instance_id"], dtype=np.int32)
        store.write_rows(start, fields if transform is None else transform(fields))
    return store


def _instance_ids(path: Path, vert: np.ndarray) -> list[int]:
    """The instance ids >= 0 of an ``instance_id`` property (ascending); an
    id that is not an integer of at least -1 is refused."""
    col = vert["instance_id"]
    if col.dtype.kind not in "iu":
        raise UserInputError(f"{path}: property instance_id is {col.dtype}, not an integer (int, -1 = static)")
    lo, hi = (int(col.min()), int(col.max())) if len(col) else (-1, -1)
    if lo < -1 or hi > np.iinfo(np.int32).max:
        raise UserInputError(f"{path}: instance_id values {lo}..{hi} are outside -1..{np.iinfo(np.int32).max} "
                             "(-1 = static, >= 0 an instance)")
    return [int(i) for i in np.unique(col) if i >= 0]


def export_splat(store: GaussianStore | str | Path, path: str | Path, rows: int = DEFAULT_CHUNK_ROWS) -> int:
    """Write the 32-byte-per-Gaussian ``.splat`` format (position f32x3,
    scale f32x3, RGBA u8x4, quaternion wxyz u8x4), most important first
    (exp(sum of log scales) * opacity, as the reference converter). Holds
    32 bytes per Gaussian in memory for the sort."""
    if not isinstance(store, GaussianStore):
        store = GaussianStore.open(store)
    rec_dtype = np.dtype([("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
    records = np.empty(store.n, rec_dtype)
    importance = np.empty(store.n, np.float32)
    for start, stop, c in store.iter_chunks(["means", "log_scales", "sh_dc", "opacity_logits", "quats"], rows):
        opacity = 1.0 / (1.0 + np.exp(-c["opacity_logits"].astype(np.float64)))
        rgb = np.clip((0.5 + SH_C0 * c["sh_dc"]) * 255.0, 0, 255)
        q = c["quats"] / np.maximum(np.linalg.norm(c["quats"], axis=1, keepdims=True), 1e-12)
        r = records[start:stop]
        r["pos"] = c["means"]
        r["scale"] = np.exp(c["log_scales"])
        r["rgba"] = np.concatenate([rgb, np.clip(opacity * 255.0, 0, 255)[:, None]], axis=1).astype(np.uint8)
        r["rot"] = np.clip(q * 128.0 + 128.0, 0, 255).astype(np.uint8)
        importance[start:stop] = np.exp(c["log_scales"].astype(np.float64).sum(1)) * opacity
    order = np.argsort(-importance, kind="stable")
    with open(path, "wb") as f:
        for start in range(0, store.n, rows):
            f.write(records[order[start:start + rows]].tobytes())
    return store.n
