"""Read point clouds from files: .npy, .npz, .pcd (ascii, binary, binary_compressed), .ply.

``read_points(path)`` returns the cloud as an (N, 3) float32 array, metres,
in the file's own frame (for a LiDAR scan: the sensor frame). Points with a
NaN or inf coordinate are dropped (organized clouds mark missing returns that
way), and so are points at exactly (0, 0, 0), which Ouster and other
organized drivers write for "no return". ``load_points`` does the same and
also says how many points it dropped and why (``PointCloud``).

Anything the reader does not understand raises ``PointCloudFormatError``
(a ``ValueError``) with a message naming the file and what is wrong; a
missing file raises the usual ``OSError``.

Formats:

* ``.npy``: a float array (N, 3+) (the first three columns are x, y, z), an
  organised one (rows, columns, 3+), as a driver's range image holds it, or
  a structured array with fields ``x``, ``y``, ``z``.
* ``.npz``: key ``xyz`` holding such an array (as ../shared/data writes them).
* ``.pcd`` (PCL 0.7): ``DATA ascii``, ``binary`` and ``binary_compressed``
  (LZF, column-major after decompression); fields ``x``, ``y``, ``z`` of any
  numeric type, other fields (``intensity``, ``ring``, padding ``_``) skipped.
* ``.ply``: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; the
  ``vertex`` element's ``x``, ``y``, ``z``. Elements before ``vertex`` must
  have no list properties (they are skipped by size).
"""

from __future__ import annotations

import logging
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

__all__ = ["PointCloud", "PointCloudFormatError", "load_points", "lzf_decompress", "read_points"]

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]


class PointCloudFormatError(ValueError):
    """A point cloud file could not be parsed; the message names the file and the problem."""


@dataclass(frozen=True, kw_only=True, slots=True)
class PointCloud:
    """A cloud read from ``path``.

    xyz: (N, 3) float32, metres, the file's frame, finite, no (0, 0, 0).
    dropped_nonfinite: points with a NaN/inf coordinate, dropped.
    dropped_zero: points at exactly (0, 0, 0) (a driver's "no return"), dropped.
    """

    path: Path
    xyz: F32
    dropped_nonfinite: int
    dropped_zero: int

    @property
    def total(self) -> int:
        """Points in the file, before dropping."""
        return int(self.xyz.shape[0]) + self.dropped_nonfinite + self.dropped_zero


def read_points(path: str | Path) -> F32:
    """The finite points of a cloud file as (N, 3) float32, metres (see module doc).

    How many points were dropped is logged at INFO; use ``load_points`` to get
    the counts.
    """
    cloud = load_points(path)
    if cloud.dropped_nonfinite or cloud.dropped_zero:
        log.info(
            "%s: dropped %d non-finite and %d zero (no-return) points of %d",
            cloud.path,
            cloud.dropped_nonfinite,
            cloud.dropped_zero,
            cloud.total,
        )
    return cloud.xyz


def load_points(path: str | Path) -> PointCloud:
    """Read a cloud file; the points and how many were dropped."""
    p = Path(path)
    suffix = p.suffix.lower()
    readers = {".npy": _read_npy, ".npz": _read_npz, ".pcd": _read_pcd, ".ply": _read_ply}
    reader = readers.get(suffix)
    if reader is None:
        msg = f"{p}: unsupported point cloud extension {suffix!r} (use one of {sorted(readers)})"
        raise PointCloudFormatError(msg)
    raw = reader(p)
    if raw.shape[0] == 0:
        msg = f"{p}: the file holds no points"
        raise PointCloudFormatError(msg)
    finite = np.isfinite(raw).all(axis=1)
    zero = finite & (raw == 0).all(axis=1)
    keep = finite & ~zero
    xyz = np.ascontiguousarray(raw[keep], dtype=np.float32)
    if xyz.shape[0] == 0:
        msg = f"{p}: none of its {raw.shape[0]} points is a valid (finite, non-zero) return"
        raise PointCloudFormatError(msg)
    return PointCloud(
        path=p,
        xyz=xyz,
        dropped_nonfinite=int((~finite).sum()),
        dropped_zero=int(zero.sum()),
    )


# ---------------------------------------------------------------- numpy files


def _xyz_from_array(a: npt.NDArray[Any], where: str) -> npt.NDArray[np.float64]:
    if a.dtype.names is not None:
        missing = [f for f in ("x", "y", "z") if f not in a.dtype.names]
        if missing:
            msg = f"{where}: structured array lacks field(s) {missing} (has {list(a.dtype.names)})"
            raise PointCloudFormatError(msg)
        flat = a.reshape(-1)
        return np.column_stack([flat[f].astype(np.float64) for f in ("x", "y", "z")])
    if a.ndim == 3 and a.shape[2] >= 3:  # organised: (rows, columns, channels)
        a = a.reshape(-1, a.shape[2])
    if a.ndim != 2 or a.shape[1] < 3:
        msg = f"{where}: expected an array of shape (N, 3+) or (rows, columns, 3+), got {a.shape}"
        raise PointCloudFormatError(msg)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        msg = f"{where}: expected a numeric array, got dtype {a.dtype}"
        raise PointCloudFormatError(msg)
    return a[:, :3].astype(np.float64)


def _read_npy(p: Path) -> npt.NDArray[np.float64]:
    try:
        a = np.load(p, allow_pickle=False)
    except (ValueError, EOFError) as exc:  # numpy's word for a corrupt or pickled file
        msg = f"{p}: not a readable .npy array ({exc})"
        raise PointCloudFormatError(msg) from None
    return _xyz_from_array(a, str(p))


def _read_npz(p: Path) -> npt.NDArray[np.float64]:
    try:
        with np.load(p, allow_pickle=False) as z:
            if "xyz" not in z.files:
                msg = f"{p}: .npz archive has no 'xyz' array (keys: {sorted(z.files)})"
                raise PointCloudFormatError(msg)
            a = z["xyz"]
    except (ValueError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, PointCloudFormatError):
            raise
        msg = f"{p}: not a readable .npz archive ({exc})"
        raise PointCloudFormatError(msg) from None
    return _xyz_from_array(a, f"{p}['xyz']")


# ---------------------------------------------------------------- PCD

_PCD_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("I", 8): "i8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("U", 8): "u8",
}
_PCD_MAX_HEADER_LINES = 64


def _read_pcd(p: Path) -> npt.NDArray[np.float64]:
    data = p.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    for _ in range(_PCD_MAX_HEADER_LINES):
        end = data.find(b"\n", pos)
        if end < 0:
            msg = f"{p}: PCD header ends before its DATA line"
            raise PointCloudFormatError(msg)
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    else:
        msg = f"{p}: no DATA line in the first {_PCD_MAX_HEADER_LINES} header lines: not a PCD?"
        raise PointCloudFormatError(msg)
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS", "DATA"):
        if key not in header:
            msg = f"{p}: PCD header lacks {key}"
            raise PointCloudFormatError(msg)
    fields = header["FIELDS"]
    sizes, types = header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(fields))
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        msg = (
            f"{p}: PCD FIELDS/SIZE/TYPE/COUNT disagree in length "
            f"({len(fields)}/{len(sizes)}/{len(types)}/{len(counts)})"
        )
        raise PointCloudFormatError(msg)
    for f in ("x", "y", "z"):
        if f not in fields:
            msg = f"{p}: PCD has no {f!r} field (FIELDS {' '.join(fields)})"
            raise PointCloudFormatError(msg)
    try:
        n_points = int(header["POINTS"][0])
        cols: list[tuple[str, str, int]] = []
        for i, (name, size, typ, count) in enumerate(
            zip(fields, sizes, types, counts, strict=True)
        ):
            code = _PCD_TYPES.get((typ.upper(), int(size)))
            if code is None:
                msg = f"{p}: PCD field {name!r} has unsupported TYPE {typ} SIZE {size}"
                raise PointCloudFormatError(msg)
            # Padding fields are all called "_"; numpy needs unique names.
            cols.append((name if name != "_" else f"_pad{i}", code, int(count)))
    except (ValueError, IndexError) as exc:
        if isinstance(exc, PointCloudFormatError):
            raise
        msg = f"{p}: malformed PCD header ({exc})"
        raise PointCloudFormatError(msg) from None
    if n_points < 0:
        msg = f"{p}: PCD POINTS is negative ({n_points})"
        raise PointCloudFormatError(msg)
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    body = data[pos:]
    if kind == "ascii":
        return _pcd_ascii(p, body, fields, counts, n_points)
    dt = np.dtype([(n, "<" + c, (k,)) if k > 1 else (n, "<" + c) for n, c, k in cols])
    if kind == "binary":
        need = n_points * dt.itemsize
        if len(body) < need:
            msg = f"{p}: PCD binary body is {len(body)} bytes, {n_points} points need {need}"
            raise PointCloudFormatError(msg)
        rec = np.frombuffer(body, dtype=dt, count=n_points)
        return np.column_stack([rec[f].astype(np.float64) for f in ("x", "y", "z")])
    if kind == "binary_compressed":
        return _pcd_compressed(p, body, cols, n_points)
    msg = f"{p}: unsupported PCD DATA kind {kind!r} (ascii, binary, binary_compressed)"
    raise PointCloudFormatError(msg)


def _pcd_ascii(
    p: Path, body: bytes, fields: list[str], counts: list[str], n_points: int
) -> npt.NDArray[np.float64]:
    # Column of each field's first value (a field with COUNT k spans k columns).
    starts: dict[str, int] = {}
    col = 0
    for name, count in zip(fields, counts, strict=True):
        starts[name] = col
        col += int(count)
    lines = [ln for ln in body.decode("ascii", errors="replace").splitlines() if ln.strip()]
    if len(lines) < n_points:
        msg = f"{p}: PCD ascii body has {len(lines)} lines, POINTS says {n_points}"
        raise PointCloudFormatError(msg)
    try:
        table = np.array([ln.split() for ln in lines[:n_points]], dtype=np.float64)
    except ValueError as exc:
        msg = f"{p}: PCD ascii body is not a table of {col} numbers per line ({exc})"
        raise PointCloudFormatError(msg) from None
    if n_points and (table.ndim != 2 or table.shape[1] != col):
        msg = f"{p}: PCD ascii rows must hold {col} numbers"
        raise PointCloudFormatError(msg)
    if n_points == 0:
        return np.zeros((0, 3))
    return table[:, [starts["x"], starts["y"], starts["z"]]]


def _pcd_compressed(
    p: Path, body: bytes, cols: list[tuple[str, str, int]], n_points: int
) -> npt.NDArray[np.float64]:
    if len(body) < 8:
        msg = f"{p}: PCD binary_compressed body is shorter than its 8-byte size header"
        raise PointCloudFormatError(msg)
    csize, usize = struct.unpack("<II", body[:8])
    item = sum(np.dtype(c).itemsize * k for _, c, k in cols)
    if usize != item * n_points:
        msg = (
            f"{p}: PCD binary_compressed says {usize} uncompressed bytes, "
            f"{n_points} points of {item} bytes need {item * n_points}"
        )
        raise PointCloudFormatError(msg)
    if len(body) < 8 + csize:
        msg = f"{p}: PCD binary_compressed body is truncated ({len(body) - 8} of {csize} bytes)"
        raise PointCloudFormatError(msg)
    raw = lzf_decompress(body[8 : 8 + csize], usize, where=str(p))
    # Column-major after decompression: all x, then all y, ...
    out: dict[str, npt.NDArray[Any]] = {}
    off = 0
    for name, code, k in cols:
        nbytes = np.dtype(code).itemsize * k * n_points
        if name in ("x", "y", "z"):
            col = np.frombuffer(raw, dtype="<" + code, count=k * n_points, offset=off)
            out[name] = col.reshape(n_points, k)[:, 0]
        off += nbytes
    return np.column_stack([out[f].astype(np.float64) for f in ("x", "y", "z")])


@njit(cache=True, nogil=True)
def _lzf_kernel(src, dst):  # type: ignore[no-untyped-def]  # numba kernel
    """LZF decompression (liblzf's format). Returns bytes written, or -1 if malformed."""
    ip = 0
    op = 0
    n_in = src.shape[0]
    n_out = dst.shape[0]
    while ip < n_in:
        ctrl = int(src[ip])
        ip += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n_in or op + length > n_out:
                return -1
            for k in range(length):
                dst[op + k] = src[ip + k]
            ip += length
            op += length
        else:  # a back reference: length (3 bits, extended) and distance
            length = ctrl >> 5
            if length == 7:
                if ip >= n_in:
                    return -1
                length += int(src[ip])
                ip += 1
            if ip >= n_in:
                return -1
            ref = op - ((ctrl & 0x1F) << 8) - int(src[ip]) - 1
            ip += 1
            length += 2
            if ref < 0 or op + length > n_out:
                return -1
            for k in range(length):  # byte by byte: the source may overlap the output
                dst[op + k] = dst[ref + k]
            op += length
    return op


def lzf_decompress(data: bytes, size: int, *, where: str = "LZF data") -> bytes:
    """Decompress liblzf data to exactly ``size`` bytes, or PointCloudFormatError."""
    src = np.frombuffer(data, dtype=np.uint8)
    dst = np.empty(size, dtype=np.uint8)
    n = int(_lzf_kernel(src, dst))
    if n != size:
        msg = f"{where}: corrupt LZF stream ({'malformed' if n < 0 else f'{n} of {size} bytes'})"
        raise PointCloudFormatError(msg)
    return dst.tobytes()


# ---------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PLY_MAX_HEADER_BYTES = 1 << 16


@dataclass(slots=True)
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy code); "list" marks a list property


def _read_ply(p: Path) -> npt.NDArray[np.float64]:
    data = p.read_bytes()
    if not data.startswith(b"ply"):
        msg = f"{p}: not a PLY file (no 'ply' magic)"
        raise PointCloudFormatError(msg)
    end = data.find(b"end_header", 0, _PLY_MAX_HEADER_BYTES)
    if end < 0:
        msg = f"{p}: PLY header has no end_header"
        raise PointCloudFormatError(msg)
    nl = data.find(b"\n", end)
    body = data[nl + 1 :] if nl >= 0 else b""
    fmt = ""
    elements: list[_PlyElement] = []
    for raw_line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw_line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    msg = f"{p}: PLY property before any element"
                    raise PointCloudFormatError(msg)
                if words[1] == "list":
                    elements[-1].props.append((words[4], "list"))
                else:
                    code = _PLY_TYPES.get(words[1])
                    if code is None:
                        msg = f"{p}: PLY property {words[2]!r} has unknown type {words[1]!r}"
                        raise PointCloudFormatError(msg)
                    elements[-1].props.append((words[2], code))
        except (IndexError, ValueError) as exc:
            if isinstance(exc, PointCloudFormatError):
                raise
            msg = f"{p}: malformed PLY header line {raw_line!r}"
            raise PointCloudFormatError(msg) from None
    vertex_at = next((k for k, e in enumerate(elements) if e.name == "vertex"), None)
    if vertex_at is None:
        msg = f"{p}: PLY has no vertex element"
        raise PointCloudFormatError(msg)
    vertex = elements[vertex_at]
    names = [n for n, _ in vertex.props]
    for f in ("x", "y", "z"):
        if f not in names:
            msg = f"{p}: PLY vertex element has no {f!r} property (has {names})"
            raise PointCloudFormatError(msg)
    for e in elements[: vertex_at + 1]:
        if any(code == "list" for _, code in e.props):
            msg = f"{p}: PLY element {e.name!r} before/at vertex has list properties (unsupported)"
            raise PointCloudFormatError(msg)
    if fmt == "ascii":
        return _ply_ascii(p, body, elements, vertex_at)
    if fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        skip = sum(_ply_dtype(e, order).itemsize * e.count for e in elements[:vertex_at])
        dt = _ply_dtype(vertex, order)
        need = skip + dt.itemsize * vertex.count
        if len(body) < need:
            msg = f"{p}: PLY body is {len(body)} bytes, its vertices need {need}"
            raise PointCloudFormatError(msg)
        rec = np.frombuffer(body, dtype=dt, count=vertex.count, offset=skip)
        return np.column_stack([rec[f].astype(np.float64) for f in ("x", "y", "z")])
    msg = f"{p}: unsupported PLY format {fmt!r} (ascii, binary_little_endian, binary_big_endian)"
    raise PointCloudFormatError(msg)


def _ply_dtype(e: _PlyElement, order: str) -> np.dtype[Any]:
    return np.dtype([(n, order + c) for n, c in e.props])


def _ply_ascii(
    p: Path, body: bytes, elements: list[_PlyElement], vertex_at: int
) -> npt.NDArray[np.float64]:
    lines = [ln for ln in body.decode("ascii", errors="replace").splitlines() if ln.strip()]
    first = sum(e.count for e in elements[:vertex_at])
    vertex = elements[vertex_at]
    rows = lines[first : first + vertex.count]
    if len(rows) < vertex.count:
        msg = f"{p}: PLY ascii body has {len(rows)} vertex lines, header says {vertex.count}"
        raise PointCloudFormatError(msg)
    names = [n for n, _ in vertex.props]
    try:
        table = np.array([ln.split()[: len(names)] for ln in rows], dtype=np.float64)
    except ValueError as exc:
        msg = f"{p}: PLY ascii vertex lines are not {len(names)} numbers each ({exc})"
        raise PointCloudFormatError(msg) from None
    if vertex.count == 0:
        return np.zeros((0, 3))
    return table[:, [names.index("x"), names.index("y"), names.index("z")]]
