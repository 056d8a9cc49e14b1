"""workers/pointcloud_io.py: every format written here byte by byte, then read back."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from workers.pointcloud_io import (
    PointCloudFormatError,
    load_points,
    lzf_decompress,
    read_points,
)

XYZ = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, 1e3], [0.125, -7.0, -0.5]], dtype=np.float32)


def data_dir() -> Path:
    env = os.environ.get("TRAVMAP_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def pcd_header(fields: str, size: str, typ: str, count: str, *, n: int, data: str) -> bytes:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {size}\nTYPE {typ}\nCOUNT {count}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only (ctrl = run length - 1, at most 32)."""
    out = bytearray()
    for k in range(0, len(raw), 32):
        chunk = raw[k : k + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


# ---------------------------------------------------------------- numpy


def test_npy_takes_the_first_three_columns(tmp_path: Path) -> None:
    p = tmp_path / "c.npy"
    np.save(p, np.column_stack([XYZ.astype(np.float64), np.arange(3.0)]))
    out = read_points(p)
    assert out.dtype == np.float32
    assert out.shape == (3, 3)
    np.testing.assert_array_equal(out, XYZ)


def test_npy_structured_fields(tmp_path: Path) -> None:
    rec = np.zeros(3, dtype=[("intensity", "f4"), ("x", "f8"), ("y", "f8"), ("z", "f8")])
    rec["x"], rec["y"], rec["z"] = XYZ.T
    np.save(tmp_path / "s.npy", rec)
    np.testing.assert_array_equal(read_points(tmp_path / "s.npy"), XYZ)


def test_npz_xyz_key_and_a_clear_error_without_it(tmp_path: Path) -> None:
    np.savez(tmp_path / "a.npz", xyz=XYZ, ring=np.arange(3))
    np.testing.assert_array_equal(read_points(tmp_path / "a.npz"), XYZ)
    np.savez(tmp_path / "b.npz", points=XYZ)
    with pytest.raises(PointCloudFormatError, match=r"b\.npz.*no 'xyz'.*points"):
        read_points(tmp_path / "b.npz")


def test_non_finite_and_zero_points_are_dropped_and_counted(tmp_path: Path) -> None:
    a = np.vstack([XYZ, [[np.nan, 0, 0], [0, 0, 0], [1, np.inf, 2], [0, 0, 0]]])
    np.save(tmp_path / "o.npy", a)
    cloud = load_points(tmp_path / "o.npy")
    np.testing.assert_array_equal(cloud.xyz, XYZ)
    assert (cloud.dropped_nonfinite, cloud.dropped_zero, cloud.total) == (2, 2, 7)


def test_an_organised_cloud_is_read_row_by_row_its_holes_dropped(tmp_path: Path) -> None:
    """A driver's (rows, columns, 3+) image: NaN and (0, 0, 0) for no return."""
    img = np.full((4, 5, 4), np.nan)
    img[1, 2] = [1.0, 2.0, 3.0, 9.0]  # x, y, z, intensity
    img[3, 0] = [4.0, 5.0, 6.0, 9.0]
    img[2, 4] = 0.0
    np.savez(tmp_path / "org.npz", xyz=img)
    cloud = load_points(tmp_path / "org.npz")
    np.testing.assert_array_equal(cloud.xyz, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert (cloud.dropped_nonfinite, cloud.dropped_zero, cloud.total) == (17, 1, 20)


@pytest.mark.parametrize(
    ("array", "match"),
    [
        (np.zeros((4, 2)), r"shape \(N, 3\+\)"),
        (np.zeros((4, 5, 2)), r"\(rows, columns, 3\+\), got \(4, 5, 2\)"),
        (np.array(["a", "b", "c"]).reshape(1, 3), "numeric"),
        (np.full((2, 3), np.nan), "none of its 2 points"),
        (np.zeros((0, 3)), "no points"),
    ],
)
def test_bad_npy_arrays(tmp_path: Path, array: npt.NDArray[np.generic], match: str) -> None:
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(PointCloudFormatError, match=match):
        read_points(tmp_path / "bad.npy")


def test_corrupt_npy_and_pickles_are_refused(tmp_path: Path) -> None:
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(PointCloudFormatError, match=r"junk\.npy"):
        read_points(tmp_path / "junk.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(PointCloudFormatError, match=r"obj\.npy"):
        read_points(tmp_path / "obj.npy")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(PointCloudFormatError, match=r"junk\.npz: not a readable \.npz"):
        read_points(tmp_path / "junk.npz")


# ---------------------------------------------------------------- PCD


def test_pcd_ascii_with_extra_fields_and_counts(tmp_path: Path) -> None:
    head = pcd_header(
        "intensity x y z normal", "4 4 4 4 4", "F F F F F", "1 1 1 1 3", n=3, data="ascii"
    )
    rows = "".join(f"9 {x} {y} {z} 0 0 1\n" for x, y, z in XYZ)
    (tmp_path / "a.pcd").write_bytes(head + rows.encode())
    np.testing.assert_array_equal(read_points(tmp_path / "a.pcd"), XYZ)


def test_pcd_binary_with_padding_and_integer_fields(tmp_path: Path) -> None:
    # x y z (f4) | "_" padding (4 bytes) | intensity (f4) | ring (u2) | "_" (2 bytes): 24 bytes
    head = pcd_header(
        "x y z _ intensity ring _",
        "4 4 4 4 4 2 1",
        "F F F U F U U",
        "1 1 1 1 1 1 2",
        n=3,
        data="binary",
    )
    body = b"".join(
        struct.pack("<fffIfHBB", x, y, z, 0xDEADBEEF, 0.5, 7, 0, 0) for x, y, z in XYZ
    )  # fmt: skip
    assert len(body) == 3 * 24
    (tmp_path / "b.pcd").write_bytes(head + body)
    np.testing.assert_array_equal(read_points(tmp_path / "b.pcd"), XYZ)


def test_pcd_binary_compressed_is_column_major_lzf(tmp_path: Path) -> None:
    cols = [XYZ[:, 0], XYZ[:, 1], XYZ[:, 2], np.array([1, 2, 3], dtype="<u2")]
    raw = b"".join(
        np.ascontiguousarray(c).astype(c.dtype.newbyteorder("<")).tobytes() for c in cols
    )
    comp = lzf_literals(raw)
    head = pcd_header("x y z ring", "4 4 4 2", "F F F U", "1 1 1 1", n=3, data="binary_compressed")
    (tmp_path / "c.pcd").write_bytes(head + struct.pack("<II", len(comp), len(raw)) + comp)
    np.testing.assert_array_equal(read_points(tmp_path / "c.pcd"), XYZ)
    # A size header that disagrees with the fields is caught, not read past.
    bad = head + struct.pack("<II", len(comp), len(raw) + 4) + comp
    (tmp_path / "d.pcd").write_bytes(bad)
    with pytest.raises(PointCloudFormatError, match=r"d\.pcd.*uncompressed bytes"):
        read_points(tmp_path / "d.pcd")


def test_lzf_golden_streams() -> None:
    # 0x02 'a' 'b' 'c': literal run of 3; 0x20 0x02: back reference, length 1+2=3,
    # distance (0<<8) + 2 + 1 = 3 -> copies "abc".
    assert lzf_decompress(b"\x02abc\x20\x02", 6) == b"abcabc"
    # 0x00 'a': one literal; 0x60 0x00: length 3+2=5 at distance 1, overlapping the output.
    assert lzf_decompress(b"\x00a\x60\x00", 6) == b"aaaaaa"
    # 0xE0 0x01 0x00: length 7 + 1 (extension byte) + 2 = 10 at distance 1.
    assert lzf_decompress(b"\x00z\xe0\x01\x00", 11) == b"z" * 11
    with pytest.raises(PointCloudFormatError, match="corrupt LZF"):
        lzf_decompress(b"\x20\x05", 3)  # reference before the start
    with pytest.raises(PointCloudFormatError, match="corrupt LZF"):
        lzf_decompress(b"\x05ab", 6)  # literal run longer than the input
    with pytest.raises(PointCloudFormatError, match="3 of 4 bytes"):
        lzf_decompress(b"\x02abc", 4)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"hello\n", "ends before its DATA line"),
        (b"x\n" * 100, "no DATA line in the first 64"),
        (
            pcd_header("a b c", "4 4 4", "F F F", "1 1 1", n=1, data="ascii") + b"1 2 3\n",
            "no 'x' field",
        ),
        (pcd_header("x y z", "4 4", "F F F", "1 1 1", n=1, data="ascii"), "disagree in length"),
        (
            pcd_header("x y z", "4 4 4", "F F F", "1 1 1", n=2, data="binary") + b"\0" * 12,
            "need 24",
        ),
        (pcd_header("x y z", "4 4 4", "F F F", "1 1 1", n=1, data="lzma"), "DATA kind 'lzma'"),
        (
            pcd_header("x y z", "3 4 4", "F F F", "1 1 1", n=1, data="binary"),
            "unsupported TYPE F SIZE 3",
        ),
        (pcd_header("x y z", "4 4 4", "F F F", "1 1 1", n=2, data="ascii") + b"1 2 3\n", "1 lines"),
        (
            pcd_header("x y z", "4 4 4", "F F F", "1 1 1", n=1, data="ascii") + b"1 two 3\n",
            "not a table",
        ),
    ],
)
def test_malformed_pcd_names_file_and_problem(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "bad.pcd"
    p.write_bytes(content)
    with pytest.raises(PointCloudFormatError, match=match) as exc:
        read_points(p)
    assert "bad.pcd" in str(exc.value)
    assert isinstance(exc.value, ValueError)


# ---------------------------------------------------------------- PLY


def ply_header(fmt: str, n: int, extra: str = "") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\ncomment written by a test\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        f"property uchar red\n{extra}end_header\n"
    ).encode()


def test_ply_ascii_with_faces_after_the_vertices(tmp_path: Path) -> None:
    head = ply_header("ascii", 3, "element face 1\nproperty list uchar int vertex_indices\n")
    body = "".join(f"{x} {y} {z} 255\n" for x, y, z in XYZ) + "3 0 1 2\n"
    (tmp_path / "a.ply").write_bytes(head + body.encode())
    np.testing.assert_array_equal(read_points(tmp_path / "a.ply"), XYZ)


@pytest.mark.parametrize(
    ("fmt", "order"), [("binary_little_endian", "<"), ("binary_big_endian", ">")]
)
def test_ply_binary(tmp_path: Path, fmt: str, order: str) -> None:
    rec = np.zeros(
        3, dtype=[("x", order + "f4"), ("y", order + "f4"), ("z", order + "f4"), ("red", "u1")]
    )
    rec["x"], rec["y"], rec["z"] = XYZ.T
    (tmp_path / "b.ply").write_bytes(ply_header(fmt, 3) + rec.tobytes())
    np.testing.assert_array_equal(read_points(tmp_path / "b.ply"), XYZ)


def test_ply_element_before_vertex_is_skipped_by_size(tmp_path: Path) -> None:
    head = (
        b"ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty double f\n"
        b"element vertex 3\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
    )
    body = struct.pack("<d", 525.0) + XYZ.astype("<f8").tobytes()
    (tmp_path / "c.ply").write_bytes(head + body)
    np.testing.assert_array_equal(read_points(tmp_path / "c.ply"), XYZ)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"PLY?\n", "no 'ply' magic"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no end_header"),
        (b"ply\nformat ascii 1.0\nelement face 1\nproperty float a\nend_header\n1\n", "no vertex"),
        (ply_header("ascii", 3) + b"1 2 3 4\n", "1 vertex lines"),
        (ply_header("binary_little_endian", 3) + b"\0" * 5, "need 39"),
        (ply_header("binary_middle_endian", 1), "unsupported PLY format"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "no 'y'"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n", "unknown type"),
    ],
)
def test_malformed_ply_names_file_and_problem(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(PointCloudFormatError, match=match) as exc:
        read_points(p)
    assert "bad.ply" in str(exc.value)


# ---------------------------------------------------------------- files


def test_unknown_extension_and_missing_file(tmp_path: Path) -> None:
    (tmp_path / "c.las").write_bytes(b"LASF")
    with pytest.raises(PointCloudFormatError, match=r"c\.las.*unsupported.*'\.las'"):
        read_points(tmp_path / "c.las")
    with pytest.raises(FileNotFoundError):
        read_points(tmp_path / "missing.pcd")


@pytest.mark.data
def test_reads_the_shared_os1_128_scan() -> None:
    path = data_dir() / "ouster_os1_128" / "scan_000000.npz"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (set TRAVMAP_DATA)")
    cloud = load_points(path)
    assert cloud.xyz.shape == (205898, 3)  # data README: ~206k valid points
    assert cloud.dropped_nonfinite == cloud.dropped_zero == 0
    assert np.isfinite(cloud.xyz).all()
