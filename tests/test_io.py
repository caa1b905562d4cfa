"""Point files: every supported format read, every bad file refused clearly, writes read back exactly."""

from __future__ import annotations

import struct
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from registration import InvalidInputError
from registration.io import POINT_SUFFIXES, WRITE_SUFFIXES, _lzf_decompress, read_points, write_points

PTS = np.random.default_rng(0).normal(size=(50, 3))


def _o3d_cloud(pts: np.ndarray, extras: bool = False) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if extras:
        rng = np.random.default_rng(1)
        pcd.normals = o3d.utility.Vector3dVector(rng.normal(size=pts.shape))
        pcd.colors = o3d.utility.Vector3dVector(rng.random(pts.shape))
    return pcd


def _lzf_literal(raw: bytes) -> bytes:
    """A valid LZF block made only of literal runs (what liblzf emits for incompressible data)."""
    out = bytearray()
    for k in range(0, len(raw), 32):
        chunk = raw[k:k + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def _pcd_header(fields: str, size: str, type_: str, count: str, n: int, data: str,
                width: int | None = None, height: int = 1) -> bytes:
    width = n if width is None else width
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\n"
            f"TYPE {type_}\nCOUNT {count}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {n}\nDATA {data}\n").encode()


# ---------------------------------------------------------------------------------------------
# formats written by Open3D


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii_", [True, False])
def test_open3d_formats(tmp_path: Path, suffix: str, ascii_: bool) -> None:
    p = tmp_path / f"cloud{suffix}"
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(PTS))
    assert o3d.io.write_point_cloud(str(p), pcd, write_ascii=ascii_)
    np.testing.assert_allclose(read_points(p), PTS, atol=1e-5 if ascii_ else 1e-12)


@pytest.mark.parametrize(
    ("suffix", "kwargs"),
    [(".ply", {"write_ascii": True}), (".ply", {}), (".pcd", {"write_ascii": True}), (".pcd", {}),
     (".pcd", {"compressed": True})],
)
def test_open3d_files_with_normals_and_colours_match_open3d(tmp_path: Path, suffix: str,
                                                            kwargs: dict[str, bool]) -> None:
    pts = np.random.default_rng(2).normal(size=(700, 3))
    pts[::5] = 0.0  # runs of equal bytes: LZF back references in the compressed PCD
    p = tmp_path / f"cloud{suffix}"
    assert o3d.io.write_point_cloud(str(p), _o3d_cloud(pts, extras=True), **kwargs)
    got = read_points(p)
    assert got.shape == (700, 3) and got.dtype == np.float64
    np.testing.assert_array_equal(got, np.asarray(o3d.io.read_point_cloud(str(p)).points))


@pytest.mark.parametrize("extra", ["", ", 'x': '\\q'"], ids=["read", "refused"])
def test_npy_header_with_a_bad_escape_warns_of_nothing(tmp_path: Path, extra: str) -> None:
    """numpy parses the header with ast, which warned (SyntaxWarning) of the invalid escape in a
    header string such as a fuzzer writes; the header is read or refused, without the warning."""
    import warnings

    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3)%s, }" % extra
    if extra:
        header = header.replace("'descr'", "'descr\\q'")  # a bad escape in a key numpy then refuses
    header += " " * (-(10 + len(header) + 1) % 64) + "\n"
    p = tmp_path / "a.npy"
    p.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode("latin1")
                  + np.arange(6.0).tobytes())
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        if extra:
            with pytest.raises(InvalidInputError, match=r"a.npy: not a readable .npy array \(its header holds a "
                                                         r"backslash at byte 17, which no numeric"):
                read_points(p)
        else:
            np.testing.assert_array_equal(read_points(p), np.arange(6.0).reshape(2, 3))
    assert not seen, [str(w.message) for w in seen]


def test_npy_headers_that_ast_warns_of_are_read_without_a_warning_from_many_threads(tmp_path: Path) -> None:
    """A header holding "1if" made ast warn (SyntaxWarning: invalid decimal literal; a fuzzer's
    header). The warnings are off while numpy parses a header, one reader at a time: from 4
    threads, no warning escapes and the process's filters are as they were."""
    import threading
    import warnings

    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1if 1 else 0, 3), }"
    header += " " * (-(10 + len(header) + 1) % 64) + "\n"
    p = tmp_path / "a.npy"
    p.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode("latin1"))
    filters = list(warnings.filters)
    errors: list[BaseException] = []

    def read() -> None:
        for _ in range(50):
            try:
                read_points(p)
            except InvalidInputError:
                continue
            except BaseException as exc:  # noqa: BLE001 - collected, asserted below
                errors.append(exc)
                return

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        threads = [threading.Thread(target=read) for _ in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
        inner = list(warnings.filters)
    assert not errors and not seen, (errors, [str(w.message) for w in seen])
    assert inner[0][:3:2] == ("always", Warning) and warnings.filters == filters


def test_npy_and_text(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", np.hstack([PTS, np.ones((50, 1))]))
    np.testing.assert_array_equal(read_points(tmp_path / "a.npy"), PTS)
    np.savetxt(tmp_path / "a.xyz", PTS)
    np.testing.assert_allclose(read_points(tmp_path / "a.xyz"), PTS)


@pytest.mark.parametrize("kind", ["ply", "pcd", "pcd_compressed", "npy"])
def test_a_signalling_nan_reads_as_nan_without_a_warning(tmp_path: Path, kind: str) -> None:
    """float32 rows with a signalling NaN: numpy's cast to float64 warned ("invalid value
    encountered in cast"), in the fresh-clone run from a mutated PLY; the row reads as NaN."""
    pts = PTS.astype("<f4")
    words = pts.view("<u4").copy()
    words[3, 0] = 0x7FA00000
    snan = words.view("<f4")
    p = tmp_path / f"s.{kind.split('_')[0]}"
    if kind == "ply":
        p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 50\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header\n" + snan.tobytes())
    elif kind == "npy":
        np.save(p, snan)
    else:
        mode = "binary_compressed" if kind == "pcd_compressed" else "binary"
        head = ("VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 50\nHEIGHT 1\n"
                f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\nDATA {mode}\n").encode()
        if mode == "binary":
            body = snan.tobytes()
        else:  # fields one after another, stored as an LZF block of literal runs only
            plain = np.ascontiguousarray(snan.T).tobytes()
            lzf = b"".join(bytes([len(plain[i:i + 32]) - 1]) + plain[i:i + 32] for i in range(0, len(plain), 32))
            body = struct.pack("<II", len(lzf), len(plain)) + lzf
        p.write_bytes(head + body)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = read_points(p)
    assert np.isnan(got[3, 0]) and np.isfinite(np.delete(got, 3, axis=0)).all()
    np.testing.assert_allclose(np.delete(got, 3, axis=0), np.delete(PTS, 3, axis=0), rtol=1e-6)


def test_kitti_bin(tmp_path: Path) -> None:
    raw = np.hstack([PTS, np.full((50, 1), 0.5)]).astype("<f4")
    raw.tofile(tmp_path / "scan.bin")
    np.testing.assert_allclose(read_points(tmp_path / "scan.bin"), PTS, atol=1e-6)
    (tmp_path / "cut.bin").write_bytes(raw.tobytes()[:-3])
    with pytest.raises(InvalidInputError, match=r"797 bytes is not a whole number of KITTI points"):
        read_points(tmp_path / "cut.bin")
    # a signalling NaN (the fuzzer wrote one) is read as NaN, without numpy's cast warning
    words = raw.view("<u4").copy()
    words[3, 0] = 0x7FA00000
    words.tofile(tmp_path / "snan.bin")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = read_points(tmp_path / "snan.bin")
    assert np.isnan(got[3, 0]) and np.isfinite(np.delete(got, 3, axis=0)).all()


# ---------------------------------------------------------------------------------------------
# hand-made PLY: every encoding, mixed property types, other elements around the vertices

_MIXED = np.array([[1.5, -2.25, 3.0], [0.1, 0.2, 0.3], [-7.0, 8.0, 1e-3]])


def _ply_mixed(fmt: str) -> bytes:
    """vertex (uchar flag, float x, double y, int tag, float z) after a face element with lists."""
    head = (f"ply\nformat {fmt} 1.0\ncomment hand made\nobj_info test\nelement face 2\n"
            "property list uchar int vertex_indices\nelement vertex 3\nproperty uchar flag\n"
            "property float x\nproperty double y\nproperty int tag\nproperty float z\n"
            "element edge 1\nproperty int a\nproperty int b\nend_header\n").encode()
    faces = [(0, 1, 2), (2, 1)]
    if fmt == "ascii":
        body = "3 0 1 2\n2 2 1\n" + "".join(f"{k} {float(x)!r} {float(y)!r} {k * 10} {float(z)!r}\n"
                                          for k, (x, y, z) in enumerate(_MIXED))
        return head + (body + "0 1\n").encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    body = b"".join(struct.pack(f"{e}B{len(f)}i", len(f), *f) for f in faces)
    body += b"".join(struct.pack(f"{e}Bfdif", k, x, y, k * 10, z) for k, (x, y, z) in enumerate(_MIXED))
    return head + body + struct.pack(f"{e}ii", 0, 1)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_mixed_types_and_elements(tmp_path: Path, fmt: str) -> None:
    p = tmp_path / "mixed.ply"
    p.write_bytes(_ply_mixed(fmt))
    got = read_points(p)
    expected = _MIXED.copy()
    if fmt != "ascii":  # x and z are float32 in the file: exactly those values, as float64
        expected[:, [0, 2]] = expected[:, [0, 2]].astype(np.float32)
    np.testing.assert_array_equal(got, expected)


def test_ply_keeps_non_finite_rows(tmp_path: Path) -> None:
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [np.inf, -np.inf, 1.0]])
    p = tmp_path / "nan.ply"
    p.write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\n"
                  b"property double y\nproperty double z\nend_header\n" + pts.astype(">f8").tobytes())
    np.testing.assert_array_equal(read_points(p), pts)  # NaN == NaN for assert_array_equal
    q = tmp_path / "nan_ascii.ply"
    q.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nend_header\n1 2 3\nnan 0 0\ninf -inf 1\n")
    np.testing.assert_array_equal(read_points(q), pts)


def _ply_faces_first(fmt: str, count_type: str, faces: np.ndarray, verts: np.ndarray) -> bytes:
    """A binary PLY of ``faces`` (F, 3) triangles (a list of ``count_type`` counts of int) before
    ``verts`` (V, 3) stored as double: the layout of a mesh whose vertices come last."""
    e = "<" if fmt == "binary_little_endian" else ">"
    count = {"uchar": "u1", "int": "i4"}[count_type]
    head = (f"ply\nformat {fmt} 1.0\nelement face {len(faces)}\n"
            f"property list {count_type} int vertex_indices\nelement vertex {len(verts)}\n"
            "property double x\nproperty double y\nproperty double z\nend_header\n").encode()
    rows = np.empty(len(faces), dtype=[("n", e + count), ("v", e + "i4", (3,))])
    rows["n"] = 3
    rows["v"] = faces
    return head + rows.tobytes() + verts.astype(e + "f8").tobytes()


@pytest.mark.parametrize(("fmt", "count_type"),
                         [("binary_little_endian", "uchar"), ("binary_big_endian", "int")])
def test_ply_many_faces_before_the_vertices_are_skipped(tmp_path: Path, fmt: str, count_type: str) -> None:
    """300,000 triangles before 1000 vertices are walked by the compiled loop and the vertices
    read exactly. (Speed is not asserted here: measured, 3 million such rows took 5 to 9 s in
    the Python loop this replaced, and 0.07-0.09 s compiled.)"""
    rng = np.random.default_rng(5)
    verts = rng.normal(size=(1000, 3))
    p = tmp_path / "mesh.ply"
    p.write_bytes(_ply_faces_first(fmt, count_type, rng.integers(0, 1000, size=(300_000, 3)), verts))
    np.testing.assert_array_equal(read_points(p), verts)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_lists_of_mixed_lengths_before_the_vertices(tmp_path: Path, fmt: str) -> None:
    """Faces of 0 to 6 corners (a signed short count), a uchar flag between two lists and a list
    of uint counts of float texture coordinates, then the vertices, then an edge element."""
    rng = np.random.default_rng(6)
    verts = rng.normal(size=(40, 3))
    corners = rng.integers(0, 7, size=5000)
    uv = rng.integers(0, 3, size=5000) * 2
    head = (f"ply\nformat {fmt} 1.0\nelement face {len(corners)}\nproperty list short int vertex_indices\n"
            "property uchar flag\nproperty list uint float texcoord\n"
            f"element vertex {len(verts)}\nproperty double x\nproperty double y\nproperty double z\n"
            "element edge 1\nproperty int a\nproperty int b\nend_header\n").encode()
    if fmt == "ascii":
        faces = "".join(f"{c} {' '.join(map(str, range(c)))} {k % 256} {u} {' '.join(['0.5'] * u)}\n"
                        for k, (c, u) in enumerate(zip(corners, uv)))
        body = (faces + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in verts.tolist()) + "0 1\n").encode()
    else:
        e = "<" if fmt == "binary_little_endian" else ">"
        body = b"".join(struct.pack(f"{e}h{c}iBI{u}f", c, *range(c), k % 256, u, *[0.5] * u)
                        for k, (c, u) in enumerate(zip(corners, uv)))
        body += verts.astype(e + "f8").tobytes() + struct.pack(f"{e}ii", 0, 1)
    p = tmp_path / "mixed_lists.ply"
    p.write_bytes(head + body)
    np.testing.assert_array_equal(read_points(p), verts)


def test_ply_list_element_larger_than_the_file_is_refused_at_once(tmp_path: Path) -> None:
    """10^17 faces of a uint count (4 bytes each at least) cannot fit in 40 bytes: refused before
    a row is walked; a walk would stop at the end of the file anyway, in the second row here."""
    head = (b"ply\nformat binary_little_endian 1.0\nelement face 100000000000000000\n"
            b"property list uint int vertex_indices\nelement vertex 1\n" + _XYZ_F4 + b"end_header\n")
    p = tmp_path / "huge.ply"
    p.write_bytes(head + struct.pack("<I3i", 3, 0, 0, 0) + bytes(24))
    at = len(head)
    with pytest.raises(InvalidInputError,
                       match=(r"huge.ply: header declares 100000000000000000 rows of element 'face' "
                              r"\(4 bytes each at least, 400000000000000000 bytes\), but the file holds "
                              rf"40 bytes from byte {at} on, before the vertices$")):
        read_points(p)
    three = head.replace(b"100000000000000000", b"3") + struct.pack("<I3iI", 3, 0, 0, 0, 7) + bytes(8)
    p.write_bytes(three)  # 3 rows of 4 bytes fit in 28; the second's 7 items do not
    with pytest.raises(InvalidInputError,
                       match=(r"the file ends inside element 'face' \(declared 3 rows\), before the "
                              rf"vertices: row 1 runs past its {len(three)} bytes \(list property "
                              r"'vertex_indices' declares 7 items of 4 bytes\)$")):
        read_points(p)


# ---------------------------------------------------------------------------------------------
# hand-made PCD


def test_pcd_ascii_counts_and_padding(tmp_path: Path) -> None:
    p = tmp_path / "a.pcd"
    p.write_bytes(_pcd_header("_ x hist y z", "4 8 4 4 4", "U F F F F", "2 1 3 1 1", 2, "ascii")
                  + b"0 0 1.5 9 9 9 2.5 -3.5\n1 1 nan 0 0 0 1e3 7\n\n")
    np.testing.assert_array_equal(read_points(p), [[1.5, 2.5, -3.5], [np.nan, 1e3, 7.0]])


def test_pcd_v5_header_without_count_or_viewpoint(tmp_path: Path) -> None:
    p = tmp_path / "old.pcd"
    p.write_bytes(b"# .PCD v.5 - Point Cloud Data file format\nVERSION .5\nFIELDS x y z\nSIZE 4 4 4\n"
                  b"TYPE F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(read_points(p), [[1, 2, 3], [4, 5, 6]])


def _mixed_pcd_records(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    dtype = np.dtype([("z", "<f8"), ("ring", "<u2"), ("x", "<f4"), ("pad", "u1", (3,)), ("y", "<i4")])
    rec = np.zeros(n, dtype=dtype)
    rec["z"] = rng.normal(size=n)
    rec["x"] = rng.normal(size=n)
    rec["y"] = rng.integers(-1000, 1000, size=n)
    rec["ring"] = 7
    return rec, np.column_stack([rec["x"].astype(np.float64), rec["y"], rec["z"]])


def test_pcd_binary_mixed_types(tmp_path: Path) -> None:
    rec, expected = _mixed_pcd_records(40)
    p = tmp_path / "b.pcd"
    header = _pcd_header("z ring x _ y", "8 2 4 1 4", "F U F U I", "1 1 1 3 1", 40, "binary")
    p.write_bytes(header + rec.tobytes())
    np.testing.assert_array_equal(read_points(p), expected)


def test_pcd_binary_compressed_literal_block(tmp_path: Path) -> None:
    rec, expected = _mixed_pcd_records(40)
    soa = b"".join(np.ascontiguousarray(rec[name]).tobytes() for name in rec.dtype.names)  # field after field
    block = _lzf_literal(soa)
    p = tmp_path / "c.pcd"
    p.write_bytes(_pcd_header("z ring x _ y", "8 2 4 1 4", "F U F U I", "1 1 1 3 1", 40, "binary_compressed")
                  + struct.pack("<II", len(block), len(soa)) + block)
    np.testing.assert_array_equal(read_points(p), expected)


def test_pcd_organised_cloud_keeps_nan_pixels(tmp_path: Path) -> None:
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan], [4.0, 5.0, 6.0], [np.nan, np.nan, np.nan]])
    p = tmp_path / "org.pcd"
    p.write_bytes(_pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 4, "binary", width=2, height=2)
                  + pts.astype("<f4").tobytes())
    got = read_points(p)
    assert got.shape == (4, 3)
    np.testing.assert_array_equal(got, pts)


def test_lzf_back_references() -> None:
    # "abc" then a 6-byte copy from 3 back (overlapping), then a 20-byte copy from 1 back (long form)
    block = b"\x02abc" + b"\x80\x02" + b"\xe0\x0b\x00"
    assert _lzf_decompress(block, 100) == b"abc" + b"abcabc" + b"c" * 20
    with pytest.raises(ValueError, match="before the start"):
        _lzf_decompress(b"\x00a\x80\x05", 100)
    with pytest.raises(ValueError, match="runs past the end"):
        _lzf_decompress(b"\x05ab", 100)
    with pytest.raises(ValueError, match="inside a back reference"):
        _lzf_decompress(b"\x00a\xe0", 100)
    with pytest.raises(ValueError, match="more than the 3 bytes"):
        _lzf_decompress(b"\x03abcd", 3)


# ---------------------------------------------------------------------------------------------
# bad files

_XYZ_F4 = b"property float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize(
    ("name", "content", "pattern"),
    [
        ("missing.ply", None, r"no such file"),
        ("empty.ply", b"", r"not a PLY file"),
        ("garbage.pcd", b"\x00\x01hello", r"not a PCD file"),
        ("truncated.ply", b"ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\n",
         r"no points could be read"),
        ("words.xyz", b"a b c\n", r"not a whitespace-separated table"),
        ("two.xyz", b"1 2\n3 4\n", r"2 columns, need at least 3"),
        ("empty.xyz", b"", r"holds no points"),
        ("bad.npy", b"not numpy", r"not a .npy file"),
        ("cloud.e57", b"xx", r"unsupported file type .e57"),
        ("noext", b"xx", r"unsupported file type \(none\)"),
        # PLY
        ("few.ply", b"ply\nformat ascii 1.0\nelement vertex 10\n" + _XYZ_F4 + b"end_header\n1 2 3\n4 5 6\n",
         r"few.ply: header declares 10 vertices, file holds 2$"),
        ("many.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n" + _XYZ_F4 + b"end_header\n1 2 3\n4 5 6\n",
         r"header declares 1 vertices, file holds 2"),
        ("cols.ply", b"ply\nformat ascii 1.0\nelement vertex 2\n" + _XYZ_F4 + b"end_header\n1 2 3\n4 5\n",
         r"cols.ply line 9: expected 3 values, got 2"),
        ("word.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n" + _XYZ_F4 + b"end_header\n1 two 3\n",
         r"word.ply line 8: not a number: 'two'"),
        ("zero.ply", b"ply\nformat ascii 1.0\nelement vertex 0\n" + _XYZ_F4 + b"end_header\n",
         r"holds no points"),
        ("noxyz.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float nx\nproperty float ny\n"
         b"property float nz\nend_header\n0 0 1\n", r"no x/y/z properties \(it has: nx, ny, nz\)"),
        ("noz.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
         b"end_header\n0 0\n", r"no z property"),
        ("faces.ply", b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
         b"end_header\n3 0 1 2\n",
         r"not a point cloud: the PLY has no 'vertex' element \(elements: face \(1\)\)"),
        ("listvertex.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n" + _XYZ_F4
         + b"property list uchar int n\nend_header\n1 2 3 0\n", r"list properties \(n\)"),
        ("fmt.ply", b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\n" + _XYZ_F4 + b"end_header\n",
         r"fmt.ply line 2: unknown PLY format 'binary_middle_endian 1.0'"),
        ("type.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n",
         r"type.ply line 4: unknown PLY property type 'float128'"),
        ("noformat.ply", b"ply\nelement vertex 1\n" + _XYZ_F4 + b"end_header\n1 2 3\n", r"no 'format' line"),
        ("count.ply", b"ply\nformat ascii 1.0\nelement vertex ten\n" + _XYZ_F4 + b"end_header\n",
         r"count.ply line 3: expected 'element <name> <count>'"),
        ("keyword.ply", b"ply\nformat ascii 1.0\nvertices 3\nend_header\n",
         r"unknown PLY header keyword 'vertices'"),
        ("cutbin.ply",
         b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n" + _XYZ_F4 + b"end_header\n"
         + bytes(12 * 3 + 5),
         r"cutbin.ply: header declares 10 vertices, file holds 3 \(41 bytes of vertex data "
         r"at 12 bytes each, need 120\)"),
        ("surplus.ply",
         b"ply\nformat binary_little_endian 1.0\nelement vertex 2\n" + _XYZ_F4 + b"end_header\n"
         + bytes(range(1, 37)), r"header declares 2 vertices, but 12 more bytes follow them"),
        ("cutface.ply", b"ply\nformat binary_little_endian 1.0\nelement face 3\nproperty list uchar int vi\n"
         b"element vertex 1\n" + _XYZ_F4 + b"end_header\n\x03" + bytes(12),
         r"the file ends inside element 'face' \(declared 3 rows\), before the vertices"),
        # a signed list count below zero stepped back into the header (-3: the header's bytes read
        # as vertices; -128: a ValueError), a float one raised on NaN or inf and took 0.5 for 0
        ("negcount.ply", b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list char int vi\n"
         b"element vertex 1\n" + _XYZ_F4 + b"end_header\n\xfd" + bytes(12),
         r"element 'face' row 0: list property 'vi' declares -3 items"),
        ("floatcount.ply", b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list float int vi\n"
         b"element vertex 1\n" + _XYZ_F4 + b"end_header\n" + struct.pack("<f", float("nan")) + bytes(12),
         r"floatcount.ply line 4: the count of list property 'vi' has type 'float', not an integer type"),
        # .npy: a bool in the shape passed the header check and np.load raised TypeError; bytes
        # after the data were accepted
        ("boolshape.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", 118)
         + b"{'descr': '<f8', 'fortran_order': False, 'shape': (True, 3), }".ljust(117) + b"\n" + bytes(48),
         r"header declares an array of shape \(True, 3\), whose dimensions are not all integers"),
        ("surplus.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", 118)
         + b"{'descr': '<f8', 'fortran_order': False, 'shape': (1, 3), }".ljust(117) + b"\n" + bytes(24 + 8),
         r"header declares an array of shape \(1, 3\) and dtype float64 \(24 bytes\), the file holds 32 bytes"),
        # PCD
        ("nodata.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n",
         r"no points could be read: the PCD header has no DATA line"),
        ("mode.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary_lzma"),
         r"mode.pcd line 11: unknown DATA 'binary_lzma'"),
        ("grid.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 10, "ascii", width=4, height=2),
         r"header declares POINTS 10 but WIDTH\*HEIGHT = 4\*2 = 8"),
        ("height0.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 4, "ascii", width=4, height=0),
         r"header declares POINTS 4 but WIDTH\*HEIGHT = 4\*0 = 0$"),  # once said 4*1 = 0
        ("nox.pcd", _pcd_header("a y z", "4 4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n",
         r"not a point cloud: the PCD has no x field \(FIELDS a y z\)"),
        ("sizes.pcd", _pcd_header("x y z", "4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n",
         r"sizes.pcd line 4: SIZE has 2 entries, FIELDS has 3 \(x y z\)"),
        ("f2.pcd", _pcd_header("x y z", "2 4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n",
         r"field 'x' has unsupported TYPE F SIZE 2"),
        ("xcount.pcd", _pcd_header("x y z", "4 4 4", "F F F", "2 1 1", 1, "ascii") + b"1 1 2 3\n",
         r"field x has COUNT 2, expected 1"),
        ("fewrows.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 3, "ascii") + b"1 2 3\n",
         r"fewrows.pcd: header declares 3 points, file holds 1$"),
        ("morerows.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n4 5 6\n",
         r"header declares 1 points, file holds 2"),
        ("rowlen.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "ascii") + b"1 2 3\n4 5 6 7\n",
         r"rowlen.pcd line 13: expected 3 values, got 4"),
        ("cutbin.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 100, "binary") + bytes(12 * 37),
         r"cutbin.pcd: header declares 100 points, file holds 37 "
         r"\(444 bytes of binary data at 12 bytes each, need 1200\)"),
        ("surplus.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary") + bytes(range(1, 25)),
         r"header declares 1 points, but 12 more bytes follow them"),
        ("prefix.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary_compressed") + b"\x01\x00",
         r"binary_compressed body is 2 bytes, shorter than its 8-byte size prefix"),
        ("cutlzf.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary_compressed")
         + struct.pack("<II", 13, 12) + _lzf_literal(bytes(12))[:7],
         r"block declares 13 compressed bytes, file holds 7 \(truncated\)"),
        ("lzfsize.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary_compressed")
         + struct.pack("<II", 13, 12) + _lzf_literal(bytes(12)),
         r"header declares 2 points \(24 bytes at 12 each\), "
         r"the compressed block holds 12 bytes \(1 points\)"),
        ("lzfbad.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary_compressed")
         + struct.pack("<II", 4, 12) + b"\x00a\x80\x05", r"corrupt binary_compressed data \(back reference"),
        ("lzfshort.pcd", _pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary_compressed")
         + struct.pack("<II", 7, 12) + _lzf_literal(bytes(6)),
         r"decompresses to 6 bytes, header declares 12"),
    ],
)
def test_bad_files(tmp_path: Path, name: str, content: bytes | None, pattern: str) -> None:
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(p)


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(InvalidInputError, match=r"d.ply: not a file"):
        read_points(tmp_path / "d.ply")


def test_wrong_npy_shape(tmp_path: Path) -> None:
    np.save(tmp_path / "flat.npy", np.ones(9))
    with pytest.raises(InvalidInputError, match=r"shape \(9,\)"):
        read_points(tmp_path / "flat.npy")


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_truncated_open3d_binary_files(tmp_path: Path, suffix: str) -> None:
    """Open3D itself returns a partial or empty cloud for these; read_points refuses them."""
    p = tmp_path / f"cloud{suffix}"
    assert o3d.io.write_point_cloud(str(p), _o3d_cloud(PTS))
    data = p.read_bytes()
    p.write_bytes(data[:-100])
    with pytest.raises(InvalidInputError, match=r"header declares 50 (vertices|points), file holds \d+ "):
        read_points(p)


def test_truncated_open3d_compressed_pcd(tmp_path: Path) -> None:
    p = tmp_path / "cloud.pcd"
    assert o3d.io.write_point_cloud(str(p), _o3d_cloud(PTS), compressed=True)
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(InvalidInputError, match=r"compressed bytes, file holds \d+ \(truncated\)"):
        read_points(p)


# ---------------------------------------------------------------------------------------------
# LAS / LAZ


def test_las_without_laspy_says_what_to_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "laspy", None)  # makes `import laspy` raise ImportError
    for name in ("a.las", "a.laz"):
        (tmp_path / name).write_bytes(b"LASF")
    with pytest.raises(InvalidInputError,
                       match=r"a.las: reading .las files needs the optional package laspy: "
                             r"pip install laspy$"):
        read_points(tmp_path / "a.las")
    with pytest.raises(InvalidInputError, match=r"pip install laspy lazrs"):
        read_points(tmp_path / "a.laz")


def _write_las(path: Path, pts: np.ndarray) -> np.ndarray:
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.01])
    header.offsets = np.array([500.0, -20.0, 3.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.write(str(path))
    return np.column_stack([las.X * 0.001 + 500.0, las.Y * 0.001 - 20.0, las.Z * 0.01 + 3.0])


def test_las_scaled_coordinates(tmp_path: Path) -> None:
    pts = np.random.default_rng(4).uniform(-100, 100, size=(300, 3))
    expected = _write_las(tmp_path / "a.las", pts)
    got = read_points(tmp_path / "a.las")
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_allclose(got, pts, atol=0.005 + 1e-9)  # quantised to the z scale 0.01 at worst


def test_las_scale_overflowing_float64_reads_as_inf_without_a_warning(tmp_path: Path) -> None:
    """A header's x scale of 1e308 times the records' integers overflows float64: inf, as a
    file's own inf reads (preprocessing drops it), and no RuntimeWarning from the library."""
    import struct
    import warnings

    pts = np.random.default_rng(5).uniform(10, 100, size=(50, 3))
    expected = _write_las(tmp_path / "a.las", pts)
    raw = bytearray((tmp_path / "a.las").read_bytes())
    raw[131:139] = struct.pack("<d", 1e308)  # LAS 1.2: the x scale factor
    (tmp_path / "big.las").write_bytes(bytes(raw))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = read_points(tmp_path / "big.las")
    assert np.isinf(got[:, 0]).all()
    np.testing.assert_array_equal(got[:, 1:], expected[:, 1:])


@pytest.mark.parametrize(("cut", "pattern"), [
    (34 * 10, r"header declares 300 points, file holds 290 \(9860 bytes of point records at 34 bytes each"),
    (5, r"header declares 300 points, file holds 299 "),
])
def test_las_truncated(tmp_path: Path, cut: int, pattern: str) -> None:
    _write_las(tmp_path / "a.las", np.zeros((300, 3)))
    (tmp_path / "cut.las").write_bytes((tmp_path / "a.las").read_bytes()[:-cut])
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(tmp_path / "cut.las")


def _laspy_or_skip(laz: bool) -> Any:
    """laspy, with a LAZ backend when ``laz``; the test skips, saying what is missing, without."""
    try:
        import laspy
    except ImportError:
        pytest.skip("laspy is not installed (the optional dependency: pip install laspy lazrs)")
    if laz and not laspy.LazBackend.detect_available():
        pytest.skip("laspy has no LAZ backend installed (pip install lazrs)")
    return laspy


def _las_claiming(path: Path, version: str, point_format: int, count: int, n: int = 10) -> int:
    """Write ``n`` points with laspy (LAS or LAZ by the suffix), then patch the header's point
    count to ``count``: the 32-bit field at byte 107, and in LAS 1.4 the 64-bit one at byte 247
    (the 32-bit one is 0 there for formats 6 and up). Returns the point record length."""
    laspy = _laspy_or_skip(path.suffix == ".laz")
    las = laspy.LasData(laspy.LasHeader(point_format=point_format, version=version))
    las.X = las.Y = las.Z = np.arange(n, dtype=np.int32)
    las.write(str(path))
    data = bytearray(path.read_bytes())
    if version == "1.4":
        struct.pack_into("<Q", data, 247, count)
        struct.pack_into("<I", data, 107, 0)
    else:
        struct.pack_into("<I", data, 107, count)
    path.write_bytes(bytes(data))
    return int(las.header.point_format.size)


@pytest.mark.parametrize(("version", "point_format", "count"), [("1.2", 3, 2**32 - 1), ("1.4", 6, 10**15)])
def test_las_point_count_beyond_the_file(tmp_path: Path, version: str, point_format: int, count: int) -> None:
    p = tmp_path / "a.las"
    record = _las_claiming(p, version, point_format, count)
    with pytest.raises(InvalidInputError,
                       match=(rf"a.las: header declares {count} points, file holds 10 \({10 * record} "
                              rf"bytes of point records at {record} bytes each, need {count * record}\)$")):
        read_points(p)


@pytest.mark.parametrize(("version", "point_format", "count"),
                         [("1.2", 3, 2**32 - 1), ("1.2", 0, 50_001), ("1.4", 6, 10**15)])
def test_laz_point_count_beyond_its_chunk_table_is_refused_before_decompressing(
        tmp_path: Path, version: str, point_format: int, count: int) -> None:
    """laspy allocates and zeroes the declared count's records before lazrs decompresses: 10^8
    points claimed by a 430-byte file took 17 s and 3.4 GB, 2^32 raised MemoryError. Its chunk
    table (one chunk of 50000 points, as laspy writes) bounds the count exactly."""
    p = tmp_path / "a.laz"
    _las_claiming(p, version, point_format, count)
    with pytest.raises(InvalidInputError,
                       match=(rf"a.laz: header declares {count} points, but its chunk table holds 50000 at most "
                              rf"\(1 chunks of 50000 points\)$")):
        read_points(p)


def _laz_variable_chunks(path: Path, n: int, monkeypatch: pytest.MonkeyPatch) -> int:
    """Write ``n`` equal points as LAZ in chunks of variable size (lazrs writes all of them in
    one), through laspy with its lazrs backend told so; the point record length."""
    laspy = _laspy_or_skip(laz=True)
    import lazrs

    backend = pytest.importorskip("laspy._compression.lazrsbackend")
    if not hasattr(backend, "lazrs"):
        pytest.skip("this laspy's lazrs backend is laid out differently")

    class _Variable:
        @staticmethod
        def new_for_compression(*args: Any) -> Any:
            return lazrs.LazVlr.new_for_compression(*args[:2], True)

    shim = type("lazrs", (), {"LazVlr": _Variable, "LasZipCompressor": lazrs.LasZipCompressor,
                              "ParLasZipCompressor": lazrs.ParLasZipCompressor})
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.X = las.Y = las.Z = np.zeros(n, dtype=np.int32)
    with monkeypatch.context() as m:
        m.setattr(backend, "lazrs", shim)
        las.write(str(path), laz_backend=laspy.LazBackend.Lazrs)
    return int(las.header.point_format.size)


def test_laz_of_variable_chunks_is_bounded_by_their_counts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One variable-size chunk of 300,000 equal points compresses about 10,000 times: read whole.
    The same file claiming one point more than its chunk holds is refused."""
    p = tmp_path / "v.laz"
    record = _laz_variable_chunks(p, 300_000, monkeypatch)
    data = bytearray(p.read_bytes())
    assert 300_000 * record > 5000 * len(data)  # compressed more than 5000 times
    np.testing.assert_array_equal(read_points(p), np.zeros((300_000, 3)))  # offsets 0, scale any
    struct.pack_into("<I", data, 107, 300_001)
    p.write_bytes(bytes(data))
    with pytest.raises(InvalidInputError, match=(r"v.laz: header declares 300001 points, but its chunk table holds "
                                                 r"300000 at most \(1 chunks of variable size\)$")):
        read_points(p)


def test_laz_points_beyond_the_machines_memory_are_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A count the chunk table allows is still refused when its records would not fit in memory
    (here a machine of 1 MB, faked)."""
    from registration import io as scan_io

    p = tmp_path / "a.laz"
    record = _las_claiming(p, "1.2", 3, 50_000)
    monkeypatch.setattr(scan_io, "_physical_memory", lambda: 10**6)
    with pytest.raises(InvalidInputError,
                       match=(rf"a.laz: header declares 50000 points of {record} bytes, {50_000 * record} bytes "
                              r"decompressed, more than the 1000000 bytes of memory this machine has$")):
        read_points(p)


def test_a_laz_whose_header_and_chunk_table_both_lie_is_refused_in_little_memory(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A count no check before reading can refuse (the chunk table's bound and the memory check
    made to pass, as a table that lies with its header would): the points are decoded chunk by
    chunk, so the read stops at the first missing chunk. laspy's own read() allocated the
    declared count's records first: 3.4 GB for 10^8 points."""
    import tracemalloc

    from registration import io as scan_io

    p = tmp_path / "a.laz"
    _las_claiming(p, "1.2", 3, 10**8)
    monkeypatch.setattr(scan_io, "_check_las_records", lambda path, laz: None)
    monkeypatch.setattr(scan_io, "_physical_memory", lambda: None)
    tracemalloc.start()
    try:
        with pytest.raises(InvalidInputError, match=r"a.laz: not a readable LAZ file \("):
            read_points(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200 * 2**20, peak  # 10^8 records of 34 bytes would be 3.4 GB


def test_las_read_in_chunks_is_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Points decoded in several chunks come out whole and in order, LAS and LAZ."""
    from registration import io as scan_io

    monkeypatch.setattr(scan_io, "_LAS_CHUNK_POINTS", 1000)
    for suffix in (".las", ".laz"):
        laspy = _laspy_or_skip(suffix == ".laz")
        las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
        las.header.scales = [0.01, 0.01, 0.01]
        las.header.offsets = [100.0, -50.0, 3.0]
        xyz = np.random.default_rng(5).integers(-10**6, 10**6, (4321, 3)).astype(np.int32)
        las.X, las.Y, las.Z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        las.write(str(tmp_path / f"c{suffix}"))
        ref = laspy.read(str(tmp_path / f"c{suffix}"))  # laspy's own whole read, scaled
        want = np.column_stack([np.asarray(ref.x), np.asarray(ref.y), np.asarray(ref.z)])
        assert want.shape == (4321, 3) and np.ptp(want[:, 0]) > 1000.0
        np.testing.assert_allclose(read_points(tmp_path / f"c{suffix}"), want, rtol=0, atol=1e-9)


def test_laz_of_one_point_repeated_is_read(tmp_path: Path) -> None:
    """What LASzip compresses best (equal points: 2600 times for 300000 in fixed chunks) reads."""
    laspy = _laspy_or_skip(laz=True)
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.X = las.Y = las.Z = np.zeros(300_000, dtype=np.int32)
    p = tmp_path / "flat.laz"
    las.write(str(p))
    assert 300_000 * 34 > 2500 * p.stat().st_size  # compressed more than 2500 times
    np.testing.assert_array_equal(read_points(p), np.broadcast_to(las.header.offsets, (300_000, 3)))


def test_las_garbage(tmp_path: Path) -> None:
    pytest.importorskip("laspy")
    (tmp_path / "g.las").write_bytes(b"LASF" + bytes(20))
    with pytest.raises(InvalidInputError, match=r"g.las: not a readable LAS file"):
        read_points(tmp_path / "g.las")


def test_laz_without_backend(tmp_path: Path) -> None:
    laspy = pytest.importorskip("laspy")
    if laspy.LazBackend.detect_available():
        pytest.skip("a LAZ backend is installed")
    (tmp_path / "a.laz").write_bytes(b"LASF")
    with pytest.raises(InvalidInputError,
                       match=r"a.laz: reading .laz needs a LAZ backend for laspy: pip install lazrs"):
        read_points(tmp_path / "a.laz")


def test_suffix_lists() -> None:
    assert set(WRITE_SUFFIXES) <= set(POINT_SUFFIXES)
    assert {".las", ".laz"} <= set(POINT_SUFFIXES)


# ---------------------------------------------------------------------------------------------
# write_points


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy", ".PLY"])
def test_write_read_round_trip_is_exact(tmp_path: Path, suffix: str) -> None:
    pts = np.random.default_rng(5).normal(scale=1e3, size=(1000, 3))
    pts[0] = (np.pi, -0.0, 5e-324)  # a subnormal and a negative zero survive too
    p = tmp_path / f"out{suffix}"
    write_points(p, pts)
    got = read_points(p)
    assert got.dtype == np.float64
    assert got.tobytes() == pts.tobytes()


_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=30, deadline=None)
@given(pts=arrays(np.float64, st.tuples(st.integers(1, 20), st.just(3)), elements=_finite),
       suffix=st.sampled_from(WRITE_SUFFIXES))
def test_write_read_round_trip_property(tmp_path_factory: pytest.TempPathFactory, pts: np.ndarray,
                                        suffix: str) -> None:
    p = tmp_path_factory.mktemp("rt") / f"pts{suffix}"
    write_points(p, pts)
    assert read_points(p).tobytes() == np.ascontiguousarray(pts).tobytes()


def test_written_files_are_standard(tmp_path: Path) -> None:
    """Other tools read what write_points writes: Open3D the PLY; Open3D's tensor reader the PCD
    (its legacy o3d.io.read_point_cloud 0.20 returns zeros for SIZE 8 PCD fields)."""
    write_points(tmp_path / "a.ply", PTS)
    write_points(tmp_path / "a.pcd", PTS)
    np.testing.assert_array_equal(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "a.ply")).points), PTS)
    t = o3d.t.io.read_point_cloud(str(tmp_path / "a.pcd"))
    np.testing.assert_array_equal(t.point.positions.numpy(), PTS)
    head = (tmp_path / "a.pcd").read_bytes()[:300]
    assert b"SIZE 8 8 8\nTYPE F F F\n" in head and b"DATA binary\n" in head
    head = (tmp_path / "a.ply").read_bytes()[:200]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert b"element vertex 50\nproperty double x\nproperty double y\nproperty double z\nend_header\n" in head


@pytest.mark.parametrize(
    ("name", "points", "pattern"),
    [
        ("a.xyz", PTS, r"a.xyz: cannot write .xyz files; use one of .ply, .pcd, .npy"),
        ("a", PTS, r"cannot write \(no suffix\) files"),
        ("a.ply", PTS[:, :2], r"a.ply: points must have shape \(N, 3\) with N >= 1, got \(50, 2\)"),
        ("a.ply", np.ones(3), r"got \(3,\)"),
        ("a.pcd", np.empty((0, 3)), r"got \(0, 3\)"),
        ("a.npy", np.where(np.arange(150).reshape(50, 3) % 40 == 7, np.nan, PTS),
         r"a.npy: 4 of 50 points have NaN or inf coordinates \(first at row 2\)"),
        ("a.ply", np.where(np.arange(150).reshape(50, 3) == 149, np.inf, PTS), r"1 of 50 points .* row 49"),
        ("a.ply", [["a", "b", "c"]], r"real numeric array, got dtype <U1"),
        ("missing_dir/a.ply", PTS, r"a.ply: cannot write \(No such file or directory\)"),
    ],
)
def test_write_points_refuses(tmp_path: Path, name: str, points: object, pattern: str) -> None:
    with pytest.raises(InvalidInputError, match=pattern):
        write_points(tmp_path / name, points)  # type: ignore[arg-type]
    assert not (tmp_path / name).exists()


# ---------------------------------------------------------------------------------------------
# the real scans in ../shared/data


@pytest.mark.realdata
@pytest.mark.parametrize(
    ("rel", "n"),
    [
        ("kitti00_patchworkpp/000000.bin", 124668),
        ("kitti00_patchworkpp/000005.bin", 123924),
        ("3dmatch_redkitchen_teaser/cloud_bin_0.ply", 258342),
        ("3dmatch_redkitchen_teaser/cloud_bin_4.ply", 313395),
        ("stanford_bunny_range_scans/bun000.ply", 40256),
        ("stanford_bunny_range_scans/bun045.ply", 40097),
        ("stanford_bunny_range_scans/bun090.ply", 30379),
        ("stanford_bunny_range_scans/bun315.ply", 35336),
        ("pcl_bunny_tiny/bun0.pcd", 397),
        ("pcl_bunny_tiny/bun4.pcd", 361),
        ("hdl_lidar_small_gicp/source.ply", 69792),
        ("hdl_lidar_small_gicp/target.ply", 69088),
        ("3dmatch_redkitchen_geotransformer_demo/ref.npy", 18977),
        ("3dmatch_redkitchen_geotransformer_demo/src.npy", 15953),
    ],
)
def test_real_files(shared_data: Path, rel: str, n: int) -> None:
    p = shared_data / rel
    pts = read_points(p)
    assert pts.shape == (n, 3) and pts.dtype == np.float64 and pts.flags.c_contiguous
    assert np.isfinite(pts).all()
    if p.suffix in (".ply", ".pcd"):  # same points as Open3D reads (float32 files: exactly)
        ref = np.asarray(o3d.io.read_point_cloud(str(p)).points)
        if "ascii" in p.read_bytes()[:300].decode("latin-1"):
            np.testing.assert_allclose(pts, ref, rtol=0, atol=1e-7)
        else:
            np.testing.assert_array_equal(pts, ref)
    elif p.suffix == ".bin":
        raw = np.fromfile(p, dtype="<f4").reshape(-1, 4)
        np.testing.assert_array_equal(pts, raw[:, :3])
    else:
        np.testing.assert_array_equal(pts, np.load(p))


@pytest.mark.realdata
def test_real_downsampled_fragment_is_a_subset_of_the_full_one(shared_data: Path) -> None:
    """SOURCES.md: GeoTransformer's ref.npy is an exact subset of cloud_bin_0.ply, so the float32
    PLY values come back as exactly the float64 values stored in the .npy."""
    full = read_points(shared_data / "3dmatch_redkitchen_teaser" / "cloud_bin_0.ply")
    ref = read_points(shared_data / "3dmatch_redkitchen_geotransformer_demo" / "ref.npy")
    as_rows = np.dtype((np.void, 24))
    assert np.isin(ref.view(as_rows).ravel(), full.view(as_rows).ravel()).all()


def test_npy_header_written_by_python_2_reads_without_a_warning(tmp_path: Path) -> None:
    """A header with Python 2's long integers, ``(4L,3L)``: numpy reads it after parsing it
    again, and warns that the file should be saved again; scanreg reads it, without the warning
    (seen from a mutated header in the property tests)."""
    import warnings

    np.save(tmp_path / "a.npy", np.arange(12.0).reshape(4, 3))
    raw = (tmp_path / "a.npy").read_bytes()
    assert b"(4, 3)," in raw
    (tmp_path / "py2.npy").write_bytes(raw.replace(b"(4, 3),", b"(4L,3L)"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = read_points(tmp_path / "py2.npy")
    np.testing.assert_array_equal(got, np.arange(12.0).reshape(4, 3))
