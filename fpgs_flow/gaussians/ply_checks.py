"""Checks of the values and sizes of 3DGS .ply files, shared by the
importer and the writers of :mod:`fpgs_flow.gaussians.ply`.

Non-finite rows are refused, never dropped: a trained scene with NaN or inf
is a failed training run or a damaged file, which the user should see at
the import rather than as a silently smaller scene. Dropping rows would
also break the row-for-row tie between the imported .ply and the store
(TemplatePlyWriter copies the source .ply and checks its positions row by
row) and give a different scene under the same .ply digest. The writers
(export_ply, write_tensors_ply, TemplatePlyWriter) refuse the same values, so that what fpgs-flow writes it can read.

Bounds past which a value is misread bytes, not a trained scene (a
little-endian body under a binary_big_endian header reads as floats with
random exponents, up to 1e38): positions within 1e8 (float32 cannot place
a metre-sized Gaussian farther out), log-scales within 88 (exp overflows
float32 past it), everything else (colours, opacity logits, quaternions,
normals) within 1e6.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

_BOUNDS = {**dict.fromkeys(("x", "y", "z", "means"), 1e8), **dict.fromkeys(("scale_0", "scale_1", "scale_2", "log_scales"), 88.0)}
_OTHER_BOUND = 1e6


def bound(name: str) -> float:
    """The largest magnitude accepted for a .ply property or a store field."""
    return _BOUNDS.get(name, _OTHER_BOUND)


class ValueScan:
    """Counts, over blocks of rows, the rows with a non-finite or an
    out-of-bounds value per property (named as the .ply names them)."""

    def __init__(self) -> None:
        self.rows = 0
        self.bad_rows = 0
        self.first_bad: int | None = None
        self.non_finite: dict[str, int] = {}
        self.out_of_bounds: dict[str, tuple[int, float]] = {}

    def add(self, columns: dict[str, np.ndarray]) -> None:
        m = len(next(iter(columns.values()))) if columns else 0
        bad = np.zeros(m, bool)
        for name, values in columns.items():
            with np.errstate(invalid="ignore"):  # signalling NaNs (misread bytes) warn on the cast
                v = np.asarray(values, np.float64).reshape(m, -1)
            finite = np.isfinite(v)
            rows_nf = ~finite.all(axis=1)
            if rows_nf.any():
                self.non_finite[name] = self.non_finite.get(name, 0) + int(rows_nf.sum())
            big = np.abs(np.where(finite, v, 0.0))
            rows_big = (big > bound(name)).any(axis=1)
            if rows_big.any():
                count, worst = self.out_of_bounds.get(name, (0, 0.0))
                self.out_of_bounds[name] = (count + int(rows_big.sum()), max(worst, float(big.max())))
            bad |= rows_nf | rows_big
        if bad.any():
            if self.first_bad is None:
                self.first_bad = self.rows + int(np.flatnonzero(bad)[0])
            self.bad_rows += int(bad.sum())
        self.rows += m

    @property
    def ok(self) -> bool:
        return self.bad_rows == 0

    def message(self, where: str) -> str:
        """One line: which properties, in how many rows, and that nothing was taken."""
        def rows(k: int) -> str:
            return f"{k} row{'s' if k != 1 else ''}"

        parts = [f"'{k}' is NaN or infinite in {rows(v)}" for k, v in self.non_finite.items()]
        parts += [f"'{k}' is beyond {bound(k):g} in {rows(c)} (up to {w:.3g})" for k, (c, w) in self.out_of_bounds.items()]
        shown = "; ".join(parts[:3]) + (f"; and {len(parts) - 3} more properties" if len(parts) > 3 else "")
        return (f"{where}: {self.bad_rows} of {self.rows} rows hold non-finite or out-of-range values (first at row "
                f"{self.first_bad}; {shown}); a scene must be finite and within range, and no row is dropped")


def store_columns(chunk: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The Gaussian fields of a store chunk (normals where it has them)."""
    names = ("means", "log_scales", "sh_dc", "sh_rest", "opacity_logits", "quats", "normals")
    return {name: chunk[name] for name in names if chunk.get(name) is not None}


def _header_bytes(path: Path) -> int | None:
    """The length of a .ply's header (through the ``end_header`` line)."""
    with open(path, "rb") as f:
        head = f.read(1 << 20)
    for end in (b"\nend_header\n", b"\nend_header\r\n"):
        at = head.find(end)
        if at >= 0:
            return at + len(end)
    return None


def check_body_size(path: Path, ply) -> None:  # type: ignore[no-untyped-def]
    """A binary body must be exactly what the header declares: plyfile
    refuses a short one, but reads a longer one (a vertex count too small,
    two files joined) without a word."""
    from plyfile import PlyListProperty

    if ply.text or any(isinstance(prop, PlyListProperty) for e in ply.elements for prop in e.properties):
        return  # ASCII, or list properties: the size follows from the values
    header = _header_bytes(path)
    if header is None:
        return
    declared = sum(len(e.data) * e.data.dtype.itemsize for e in ply.elements)
    extra = path.stat().st_size - header - declared
    if extra > 0:
        counts = ", ".join(f"element {e.name}: {len(e.data)}" for e in ply.elements)
        raise UserInputError(f"{path}: {extra} bytes follow the data its header declares ({counts}): a wrong element count, "
                             "or a corrupt file")


def _scan(vert: np.ndarray, names: list[str], step: int) -> ValueScan:
    scan = ValueScan()
    for start in range(0, len(vert), step):
        block = vert[start:start + step]
        scan.add({name: block[name] for name in names})
    return scan


def check_values(path: Path, ply, vert: np.ndarray, names: list[str], step: int) -> None:  # type: ignore[no-untyped-def]
    """Refuse non-finite or implausible values (see _BOUNDS) in one line; for
    a binary file whose bytes read well in the other byte order, say that the
    header's format line is wrong."""
    scan = _scan(vert, names, step)
    if scan.ok:
        return
    msg = scan.message(str(path))
    if not ply.text:
        sample = np.asarray(vert[: min(len(vert), 65536)])
        if _scan(sample.view(sample.dtype.newbyteorder()), names, step).ok:
            declared = "binary_little_endian" if ply.byte_order == "<" else "binary_big_endian"
            other = "big" if ply.byte_order == "<" else "little"
            msg = (f"{path}: its body reads as {other}-endian data, but the header says 'format {declared}' "
                   f"({scan.bad_rows} of {scan.rows} rows are NaN, infinite or implausible as declared); fix the format line")
    raise UserInputError(msg)
