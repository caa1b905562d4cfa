"""Reading and writing point files. Bad files raise, never return empty or partial clouds.

Read (:func:`read_points`): .npy, .ply, .pcd, KITTI .bin, .xyz/.txt/.pts, and .las/.laz when
laspy is installed (an optional dependency: ``pip install laspy``, plus ``lazrs`` for .laz).
Write (:func:`write_points`): .ply, .pcd and .npy, all float64, so that a written file reads
back bit for bit.

PLY (ascii, binary little and big endian) and PCD (ascii, binary, binary_compressed) are
parsed here rather than by Open3D, because Open3D returns an empty or partial cloud for a bad
file without raising. The header is checked against the body: a file with fewer points than
its header declares, a binary body shorter (or longer) than the header implies, a PLY without
a vertex element or without x/y/z properties all raise :class:`InvalidInputError`, with the
path and the numbers involved. What a header declares (points, header and record lengths, LAS
record counts, LAZ chunk sizes, chunk tables and layers) is checked against the file's size
before anything is allocated for it, so a few hundred bytes claiming 10^11 points are refused
at once. A LAZ file's point count, which compression keeps from bounding by the file's size (one
point repeated compresses 2,800 to 27,000 times), must fit in its chunk table (chunks of a fixed
size, or the counts of variable ones) and, decompressed, in the machine's memory.

Every point the file holds is returned, in file order, in the file's own frame. Nothing is
dropped silently: rows whose coordinates are NaN or infinite (e.g. the invalid pixels of an
organised PCD) are kept; preprocessing drops them later. Coordinates stored as float32 come
back as the same values in float64; ascii values are parsed directly to float64.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import struct
import threading
import tokenize
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .checks import existing_file
from .errors import InvalidInputError

__all__ = ["read_points", "write_points", "POINT_SUFFIXES", "WRITE_SUFFIXES"]

log = logging.getLogger(__name__)

POINT_SUFFIXES = (".npy", ".ply", ".pcd", ".bin", ".xyz", ".txt", ".pts", ".las", ".laz")
"""Suffixes :func:`read_points` accepts (case-insensitive)."""

WRITE_SUFFIXES = (".ply", ".pcd", ".npy")
"""Suffixes :func:`write_points` accepts (case-insensitive)."""

# ---------------------------------------------------------------------------------------------
# text tables and numpy


def _read_text(path: Path) -> NDArray[np.float64]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled below
            arr = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=("#", "//"))
    except ValueError as exc:
        msg = f"{path}: not a whitespace-separated table of numbers ({exc})"
        raise InvalidInputError(msg) from None
    if arr.size and arr.shape[1] < 3:
        msg = f"{path}: rows have {arr.shape[1]} columns, need at least 3 (x y z)"
        raise InvalidInputError(msg)
    return arr[:, :3] if arr.size else arr.reshape(0, 3)


# the header readers by format version; 3.0 differs from 2.0 only in allowing UTF-8 field names
_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0,
                (3, 0): np.lib.format.read_array_header_2_0}


_NPY_WARNINGS = threading.Lock()  # held while numpy reads a .npy file with its header's warnings off


@contextlib.contextmanager
def _npy_quiet() -> Iterator[None]:
    """numpy's warnings about a .npy header off, one reader at a time (the filters are global).

    ast's "invalid escape sequence" (DeprecationWarning, from 3.12 SyntaxWarning) for a header
    holding "1if" is kept from the caller, and so is numpy's UserWarning that a header written
    by Python 2 (``(4L, 3L)``) "required additional header parsing": it reads the same."""
    with _NPY_WARNINGS, warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", "Reading `.npy` or `.npz` file required additional header parsing",
                                UserWarning)
        yield


def _read_npy(path: Path) -> NDArray[np.float64]:
    head = _read_head(path, 12)
    if head[:6] != b"\x93NUMPY":  # np.load would open a zip archive (.npz) or unpickle instead
        kind = "; it is a zip archive (.npz?)" if head.startswith(b"PK") else ""
        msg = f"{path}: not a .npy file (starts with {head[:6]!r}, not b'\\x93NUMPY'{kind})"
        raise InvalidInputError(msg)
    # numpy reads the header's declared length (up to 4 GiB in format 2.0) before checking it
    at, length = (10, head[8:10]) if head[6:7] == b"\x01" else (12, head[8:12])
    declared = int.from_bytes(length, "little")
    size = path.stat().st_size
    if at + declared > size:
        msg = (f"{path}: .npy header of {declared} bytes declared at byte {at - len(length)}, "
               f"the file holds {size}")
        raise InvalidInputError(msg)
    # numpy parses the header with ast, which warns of a bad escape ("\\q") in its strings
    # (DeprecationWarning, from 3.12 SyntaxWarning). A numeric array's header, all this reads,
    # holds no backslash (np.save writes a dtype string such as '<f8'): refused first.
    # (numpy refuses a header over 10000 bytes itself.)
    text = _read_head(path, at + min(declared, 10_001))[at:]
    slash = text.find(b"\\")
    if slash >= 0:
        msg = (f"{path}: not a readable .npy array (its header holds a backslash at byte "
               f"{at + slash}, which no numeric array's header does)")
        raise InvalidInputError(msg)
    try:  # the header first: np.load allocates what it declares before reading the data
        with path.open("rb") as fh, _npy_quiet():
            version = np.lib.format.read_magic(fh)
            if version not in _NPY_HEADERS:
                raise ValueError(f"format version {version[0]}.{version[1]} is not 1.0, 2.0 or 3.0")
            shape, _, dtype = _NPY_HEADERS[version](fh)
            avail = size - fh.tell()
    except (ValueError, SyntaxError, TypeError, tokenize.TokenError, RecursionError, OSError, EOFError) as exc:
        # numpy parses the header with ast, and a header ast refuses again with tokenize; a header
        # dict whose keys mix types makes numpy's sorted(d.keys()) raise TypeError
        msg = f"{path}: not a readable .npy array (header: {type(exc).__name__}: {str(exc)[:200]})"
        raise InvalidInputError(msg) from None
    if any(type(d) is not int for d in shape):  # (True, 3) passes the header check, then np.load raises TypeError
        msg = f"{path}: header declares an array of shape {shape}, whose dimensions are not all integers"
        raise InvalidInputError(msg)
    if any(not 0 <= d < 2**63 for d in shape):  # numpy counts the elements in int64
        msg = f"{path}: header declares an array of shape {shape}, a dimension outside 0 .. 2**63 - 1"
        raise InvalidInputError(msg)
    need = math.prod(shape) * dtype.itemsize
    if need != avail:  # short: truncated; long: not what np.save writes (PLY and PCD refuse a surplus too)
        msg = (f"{path}: header declares an array of shape {shape} and dtype {dtype} ({need} bytes), "
               f"the file holds {avail} bytes of data")
        raise InvalidInputError(msg)
    try:
        with _npy_quiet():  # (it parses the header again)
            arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        msg = f"{path}: not a readable .npy array ({exc})"
        raise InvalidInputError(msg) from None
    if arr.ndim != 2 or arr.shape[1] < 3:
        msg = f"{path}: array has shape {arr.shape}, need (N, 3) or more columns"
        raise InvalidInputError(msg)
    if arr.dtype.kind not in "iuf":  # complex would lose its imaginary part, timedelta its unit
        msg = f"{path}: array dtype {arr.dtype} is not an integer or floating-point type"
        raise InvalidInputError(msg)
    with np.errstate(invalid="ignore"):  # a signalling NaN warns on the cast; it stays NaN
        return np.asarray(arr[:, :3], dtype=np.float64)


def _read_kitti_bin(path: Path) -> NDArray[np.float64]:
    """KITTI velodyne scan: little-endian float32 rows (x, y, z, reflectance)."""
    size = path.stat().st_size
    if size % 16:
        msg = f"{path}: {size} bytes is not a whole number of KITTI points (16 bytes each: x, y, z, r)"
        raise InvalidInputError(msg)
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    with np.errstate(invalid="ignore"):  # a signalling NaN in the file warns on the cast; it stays NaN
        return raw[:, :3].astype(np.float64)


# ---------------------------------------------------------------------------------------------
# shared by PLY and PCD


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        msg = f"{path}: cannot read ({exc.strerror})"
        raise InvalidInputError(msg) from None


def _read_head(path: Path, size: int) -> bytes:
    """The first ``size`` bytes of the file (fewer if it is shorter)."""
    try:
        with path.open("rb") as fh:
            return fh.read(size)
    except OSError as exc:
        msg = f"{path}: cannot read ({exc.strerror})"
        raise InvalidInputError(msg) from None


def _count(word: str) -> int | None:
    """``word`` as a count: a non-negative integer of at most 18 ASCII digits, else None
    (``str.isdigit`` alone accepts superscripts such as '\u00b2', which ``int`` refuses)."""
    return int(word) if word.isascii() and word.isdigit() and len(word) <= 18 else None


def _split_header(path: Path, data: bytes, kind: str, last: str) -> tuple[list[str], int]:
    """The header lines (up to and including the first line whose first word is ``last``) and the
    byte offset where the body starts."""
    lines: list[str] = []
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        end = len(data) if nl < 0 else nl + 1
        line = data[pos:end].decode("latin-1").strip()
        lines.append(line)
        pos = end
        words = line.split()
        if words and words[0].lower() == last.lower():
            return lines, pos
    msg = (f"{path}: no points could be read: the {kind} header has no {last} line "
           f"(read {len(lines)} lines; file truncated or not a {kind} file)")
    raise InvalidInputError(msg)


def _data_lines(body: bytes) -> list[bytes]:
    """The lines of an ascii body, trailing blank lines removed."""
    lines = body.split(b"\n")
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def _parse_rows(path: Path, rows: list[bytes], first_line: int, ncols: int) -> NDArray[np.float64]:
    """(len(rows), ncols) float64 from ascii rows; ``first_line`` is the file line of ``rows[0]``."""
    for k, row in enumerate(rows):
        if len(row.split()) != ncols:
            msg = f"{path} line {first_line + k}: expected {ncols} values, got {len(row.split())}"
            raise InvalidInputError(msg)
    try:
        flat = np.array(b" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        for k, row in enumerate(rows):
            for tok in row.split():
                try:
                    float(tok)
                except ValueError:
                    msg = f"{path} line {first_line + k}: not a number: {tok.decode('latin-1')!r}"
                    raise InvalidInputError(msg) from None
        raise  # pragma: no cover - numpy and float() disagree
    return flat.reshape(len(rows), ncols)


def _check_surplus(path: Path, data: bytes, end: int, declared: int, noun: str) -> None:
    """A binary body must end where the header says; a longer one means the header lies."""
    surplus = data[end:]
    if surplus.strip(b" \t\r\n\x00"):
        msg = (f"{path}: header declares {declared} {noun}, but {len(surplus)} more bytes follow them "
               f"(the header's count is wrong or the file is not what it says)")
        raise InvalidInputError(msg)


# ---------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class _PlyProperty:
    name: str
    dtype: str  # numpy type code of the value (list items for a list)
    count_dtype: str | None = None  # numpy type code of a list's length, None for a scalar


@dataclass
class _PlyElement:
    name: str
    count: int
    line: int
    props: list[_PlyProperty] = field(default_factory=list)


def _ply_type(path: Path, lineno: int, name: str) -> str:
    try:
        return _PLY_TYPES[name]
    except KeyError:
        msg = f"{path} line {lineno}: unknown PLY property type {name!r}"
        raise InvalidInputError(msg) from None


def _parse_ply_header(path: Path, lines: list[str]) -> tuple[str, list[_PlyElement]]:
    fmt: str | None = None
    elements: list[_PlyElement] = []
    for lineno, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _PLY_FORMATS:
                msg = (f"{path} line {lineno}: unknown PLY format {' '.join(words[1:])!r}; "
                       f"expected one of {', '.join(_PLY_FORMATS)}")
                raise InvalidInputError(msg)
            fmt = words[1]
        elif words[0] == "element":
            count = _count(words[2]) if len(words) == 3 else None
            if count is None:
                msg = (f"{path} line {lineno}: expected 'element <name> <count>' (count: at most 18 digits), "
                       f"got {line[:80]!r}")
                raise InvalidInputError(msg)
            elements.append(_PlyElement(words[1], count, lineno))
        elif words[0] == "property":
            if not elements:
                msg = f"{path} line {lineno}: property before any element"
                raise InvalidInputError(msg)
            if len(words) == 5 and words[1] == "list":
                prop = _PlyProperty(words[4], _ply_type(path, lineno, words[3]),
                                    _ply_type(path, lineno, words[2]))
                if np.dtype(prop.count_dtype).kind not in "iu":  # a NaN, inf or 0.5 of items
                    msg = (f"{path} line {lineno}: the count of list property {words[4]!r} has type "
                           f"{words[2]!r}, not an integer type")
                    raise InvalidInputError(msg)
            elif len(words) == 3:
                prop = _PlyProperty(words[2], _ply_type(path, lineno, words[1]))
            else:
                msg = f"{path} line {lineno}: expected 'property <type> <name>', got {line!r}"
                raise InvalidInputError(msg)
            elements[-1].props.append(prop)
        else:
            msg = f"{path} line {lineno}: unknown PLY header keyword {words[0]!r}"
            raise InvalidInputError(msg)
    if fmt is None:
        msg = f"{path}: the PLY header has no 'format' line"
        raise InvalidInputError(msg)
    return fmt, elements


def _ply_vertex(path: Path, elements: list[_PlyElement]) -> tuple[int, list[int]]:
    """Index of the vertex element and the positions of its x, y, z properties."""
    names = [e.name for e in elements]
    if "vertex" not in names:
        found = ", ".join(f"{e.name} ({e.count})" for e in elements) or "none"
        msg = f"{path}: not a point cloud: the PLY has no 'vertex' element (elements: {found})"
        raise InvalidInputError(msg)
    vi = names.index("vertex")
    vertex = elements[vi]
    props = [p.name for p in vertex.props]
    missing = [c for c in ("x", "y", "z") if c not in props]
    if missing:
        msg = (f"{path}: not a point cloud: the vertex element has no {'/'.join(missing)} "
               f"propert{'y' if len(missing) == 1 else 'ies'} (it has: {', '.join(props) or 'none'})")
        raise InvalidInputError(msg)
    lists = [p.name for p in vertex.props if p.count_dtype is not None]
    if lists:
        msg = f"{path}: the vertex element has list properties ({', '.join(lists)}), which are not supported"
        raise InvalidInputError(msg)
    return vi, [props.index(c) for c in ("x", "y", "z")]


@numba.njit(cache=True, nogil=True)
def _walk_list_rows(data: NDArray[np.uint8], pos: int, rows: int, sizes: NDArray[np.int64],
                    items: NDArray[np.int64], signed: NDArray[np.bool_],
                    big: bool) -> tuple[int, int, int, int]:
    """Walk ``rows`` rows of a binary PLY element from byte ``pos`` of ``data``. Property ``k`` of
    a row is a scalar of ``sizes[k]`` bytes when ``items[k]`` < 0, else a list: a count of
    ``sizes[k]`` bytes (``signed[k]``: two's complement; ``big``: big endian), then that many
    items of ``items[k]`` bytes each.

    Returns ``(end, row, prop, count)``: ``end`` >= 0 is the byte just past the last row; -1: the
    data ends inside row ``row`` (at property ``prop``, a list of ``count`` items, 0 when its count
    itself is cut); -2: property ``prop`` of row ``row`` is a list of ``count`` < 0 items. A
    count's items are not read, so a walk takes as many steps as the file has bytes at most."""
    end = data.shape[0]
    for row in range(rows):
        for k in range(sizes.shape[0]):
            size = sizes[k]
            if pos + size > end:
                return -1, row, k, 0
            if items[k] < 0:
                pos += size
                continue
            count = np.int64(0)
            for b in range(size):  # the count's bytes, least significant first
                byte = data[pos + size - 1 - b] if big else data[pos + b]
                count |= np.int64(byte) << (8 * b)
            if signed[k] and count >= np.int64(1) << (8 * size - 1):
                count -= np.int64(1) << (8 * size)
            if count < 0:  # a signed count: it would step back into the header
                return -2, row, k, int(count)
            pos += size + count * items[k]
            if pos > end:
                return -1, row, k, int(count)
    return pos, 0, 0, 0


def _skip_binary_element(path: Path, element: _PlyElement, data: bytes, pos: int, endian: str) -> int:
    """Byte offset just past ``element`` in a binary body starting at ``pos``."""
    # the rows must fit in the file even at their shortest (scalars and list counts, every list
    # empty), before anything is walked
    least = sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in element.props)
    avail = len(data) - pos
    if element.count * least > avail:
        lists = " at least" if any(p.count_dtype is not None for p in element.props) else ""
        msg = (f"{path}: header declares {element.count} rows of element {element.name!r} ({least} bytes "
               f"each{lists}, {element.count * least} bytes), but the file holds {avail} bytes from byte "
               f"{pos} on, before the vertices")
        raise InvalidInputError(msg)
    if all(p.count_dtype is None for p in element.props):
        return pos + element.count * least
    sizes = np.array([np.dtype(p.count_dtype or p.dtype).itemsize for p in element.props], dtype=np.int64)
    items = np.array([-1 if p.count_dtype is None else np.dtype(p.dtype).itemsize for p in element.props],
                     dtype=np.int64)
    signed = np.array([p.count_dtype is not None and np.dtype(p.count_dtype).kind == "i"
                       for p in element.props], dtype=np.bool_)
    end, row, k, count = _walk_list_rows(np.frombuffer(data, dtype=np.uint8), pos, element.count,
                                         sizes, items, signed, endian == ">")
    if end == -2:
        msg = (f"{path}: element {element.name!r} row {row}: list property {element.props[k].name!r} "
               f"declares {count} items")
        raise InvalidInputError(msg)
    if end < 0:
        prop = element.props[k]
        what = (f" (list property {prop.name!r} declares {count} items of {items[k]} bytes)"
                if prop.count_dtype is not None and count else "")
        msg = (f"{path}: the file ends inside element {element.name!r} (declared {element.count} rows), "
               f"before the vertices: row {row} runs past its {len(data)} bytes{what}")
        raise InvalidInputError(msg)
    return int(end)


def _read_ply(path: Path, data: bytes) -> NDArray[np.float64]:
    lines, body_at = _split_header(path, data, "PLY", "end_header")
    fmt, elements = _parse_ply_header(path, lines)
    vi, xyz = _ply_vertex(path, elements)
    vertex = elements[vi]
    n = vertex.count
    last = vi == len(elements) - 1
    log.debug("%s: PLY %s, %d vertices, elements %s", path, fmt, n, [e.name for e in elements])
    if fmt == "ascii":
        rows = _data_lines(data[body_at:])
        before = sum(e.count for e in elements[:vi])  # ascii PLY: one row per line
        held = max(0, len(rows) - before)
        if held < n or (last and held > n):
            after = f" (after {before} rows of earlier elements)" if before else ""
            msg = f"{path}: header declares {n} vertices, file holds {held}{after}"
            raise InvalidInputError(msg)
        table = _parse_rows(path, rows[before:before + n], len(lines) + before + 1, len(vertex.props))
        return table[:, xyz]
    endian = _PLY_FORMATS[fmt]
    pos = body_at
    for element in elements[:vi]:
        pos = _skip_binary_element(path, element, data, pos, endian)
    dtype = np.dtype([(f"p{k}", endian + p.dtype) for k, p in enumerate(vertex.props)])
    need = n * dtype.itemsize
    avail = len(data) - pos
    if avail < need:
        msg = (f"{path}: header declares {n} vertices, file holds {avail // dtype.itemsize} "
               f"({avail} bytes of vertex data at {dtype.itemsize} bytes each, need {need})")
        raise InvalidInputError(msg)
    if last:
        _check_surplus(path, data, pos + need, n, "vertices")
    rec = np.frombuffer(data, dtype=dtype, count=n, offset=pos)
    out = np.empty((n, 3), dtype=np.float64)
    with np.errstate(invalid="ignore"):  # a signalling NaN warns on the cast; it stays NaN
        for c, k in enumerate(xyz):
            out[:, c] = rec[f"p{k}"]
    return out


# ---------------------------------------------------------------------------------------------
# PCD


def _lzf_decompress(src: bytes, expected: int) -> bytes:
    """liblzf decompression (the codec of PCD ``binary_compressed``); ValueError if corrupt."""
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n:
                raise ValueError(f"literal run at byte {i - 1} runs past the end of the block")
            out += src[i:i + length]
            i += length
        else:  # back reference: length (ctrl >> 5) + 2, distance from the low bits and the next byte
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("block ends inside a back reference")
                length += src[i]
                i += 1
            if i >= n:
                raise ValueError("block ends inside a back reference")
            back = ((ctrl & 0x1F) << 8) + src[i] + 1
            i += 1
            length += 2
            start = len(out) - back
            if start < 0:
                raise ValueError(f"back reference {back} bytes before the start of the output")
            if back >= length:
                out += out[start:start + length]
            else:  # overlapping copy repeats the last `back` bytes
                out += (out[start:] * (length // back + 1))[:length]
        if len(out) > expected:
            raise ValueError(f"decompresses to more than the {expected} bytes declared")
    return bytes(out)


_PCD_KINDS = {"F": "f", "I": "i", "U": "u"}


def _pcd_fields(path: Path, header: dict[str, tuple[int, list[str]]]) -> list[tuple[str, np.dtype[Any], int]]:
    """(name, little-endian dtype, count) of every field."""
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            msg = f"{path}: the PCD header has no {key} line"
            raise InvalidInputError(msg)
    names = header["FIELDS"][1]
    nf = len(names)
    counts_words = header.get("COUNT", (0, ["1"] * nf))[1]
    fields: list[tuple[str, np.dtype[Any], int]] = []
    for key, words in (("SIZE", header["SIZE"][1]), ("TYPE", header["TYPE"][1]), ("COUNT", counts_words)):
        if len(words) != nf:
            lineno = header[key][0] if key in header else 0
            msg = f"{path} line {lineno}: {key} has {len(words)} entries, FIELDS has {nf} ({' '.join(names)})"
            raise InvalidInputError(msg)
    for name, size, kind, count in zip(names, header["SIZE"][1], header["TYPE"][1], counts_words):
        kind = kind.upper()
        sizes = ("4", "8") if kind == "F" else ("1", "2", "4", "8")
        if kind not in _PCD_KINDS or size not in sizes:
            msg = f"{path} line {header['TYPE'][0]}: field {name!r} has unsupported TYPE {kind} SIZE {size}"
            raise InvalidInputError(msg)
        number = _count(count)
        if number is None or number < 1:
            msg = f"{path} line {header['COUNT'][0]}: field {name!r} has COUNT {count[:40]!r}, need 1 or more"
            raise InvalidInputError(msg)
        fields.append((name, np.dtype("<" + _PCD_KINDS[kind] + size), number))
    for c in ("x", "y", "z"):
        found = [f for f in fields if f[0] == c]
        if not found:
            msg = f"{path}: not a point cloud: the PCD has no {c} field (FIELDS {' '.join(names)})"
            raise InvalidInputError(msg)
        if found[0][2] != 1:
            msg = f"{path}: field {c} has COUNT {found[0][2]}, expected 1"
            raise InvalidInputError(msg)
    return fields


def _pcd_count(path: Path, header: dict[str, tuple[int, list[str]]]) -> int:
    def number(key: str) -> int | None:
        if key not in header:
            return None
        lineno, words = header[key]
        value = _count(words[0]) if len(words) == 1 else None
        if value is None:
            msg = (f"{path} line {lineno}: {key} must be one non-negative integer of at most 18 digits, "
                   f"got {' '.join(words)[:80]!r}")
            raise InvalidInputError(msg)
        return value

    points, width, height = number("POINTS"), number("WIDTH"), number("HEIGHT")
    grid = None if width is None else width * (1 if height is None else height)
    if points is not None and grid is not None and points != grid:
        msg = f"{path}: header declares POINTS {points} but WIDTH*HEIGHT = {width}*{1 if height is None else height} = {grid}"
        raise InvalidInputError(msg)
    n = points if points is not None else grid
    if n is None:
        msg = f"{path}: the PCD header has neither POINTS nor WIDTH"
        raise InvalidInputError(msg)
    return n


def _read_pcd(path: Path, data: bytes) -> NDArray[np.float64]:
    lines, body_at = _split_header(path, data, "PCD", "DATA")
    header: dict[str, tuple[int, list[str]]] = {}
    for lineno, line in enumerate(lines, start=1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        key = words[0].upper()
        if key == "COLUMNS":  # PCD v.5 and older spelled FIELDS this way
            key = "FIELDS"
        header[key] = (lineno, words[1:])
    data_line, data_words = header["DATA"]
    mode = data_words[0].lower() if data_words else ""
    if mode not in ("ascii", "binary", "binary_compressed"):
        msg = (f"{path} line {data_line}: unknown DATA {' '.join(data_words)!r}; "
               f"expected ascii, binary or binary_compressed")
        raise InvalidInputError(msg)
    fields = _pcd_fields(path, header)
    n = _pcd_count(path, header)
    names = [f[0] for f in fields]
    log.debug("%s: PCD %s, %d points, fields %s", path, mode, n, names)
    if n == 0:
        return np.empty((0, 3), dtype=np.float64)
    # `out` is allocated only once the body is known to hold the n points the header claims
    if mode == "ascii":
        rows = _data_lines(data[body_at:])
        if len(rows) != n:
            msg = f"{path}: header declares {n} points, file holds {len(rows)}"
            raise InvalidInputError(msg)
        out = np.empty((n, 3), dtype=np.float64)
        starts = np.cumsum([0] + [f[2] for f in fields])
        table = _parse_rows(path, rows, len(lines) + 1, int(starts[-1]))
        for c, name in enumerate(("x", "y", "z")):
            out[:, c] = table[:, starts[names.index(name)]]
        return out
    point_size = sum(f[1].itemsize * f[2] for f in fields)
    if mode == "binary":
        avail = len(data) - body_at
        if avail < n * point_size:
            msg = (f"{path}: header declares {n} points, file holds {avail // point_size} "
                   f"({avail} bytes of binary data at {point_size} bytes each, need {n * point_size})")
            raise InvalidInputError(msg)
        _check_surplus(path, data, body_at + n * point_size, n, "points")
        out = np.empty((n, 3), dtype=np.float64)
        dtype = np.dtype([(f"f{k}", f[1], (f[2],)) if f[2] > 1 else (f"f{k}", f[1])
                          for k, f in enumerate(fields)])
        rec = np.frombuffer(data, dtype=dtype, count=n, offset=body_at)
        with np.errstate(invalid="ignore"):  # a signalling NaN warns on the cast; it stays NaN
            for c, name in enumerate(("x", "y", "z")):
                out[:, c] = rec[f"f{names.index(name)}"]
        return out
    # binary_compressed: uint32 compressed size, uint32 uncompressed size, then an LZF block that
    # holds the fields one after another (all x, then all y, ...), not point by point
    if len(data) - body_at < 8:
        msg = (f"{path}: binary_compressed body is {len(data) - body_at} bytes, "
               f"shorter than its 8-byte size prefix")
        raise InvalidInputError(msg)
    comp, raw = struct.unpack_from("<II", data, body_at)
    avail = len(data) - body_at - 8
    if avail < comp:
        msg = (f"{path}: binary_compressed block declares {comp} compressed bytes, "
               f"file holds {avail} (truncated)")
        raise InvalidInputError(msg)
    if raw != n * point_size:
        msg = (f"{path}: header declares {n} points ({n * point_size} bytes at {point_size} each), "
               f"the compressed block holds {raw} bytes ({raw / point_size:g} points)")
        raise InvalidInputError(msg)
    _check_surplus(path, data, body_at + 8 + comp, n, "points")
    try:
        plain = _lzf_decompress(data[body_at + 8:body_at + 8 + comp], raw)
    except ValueError as exc:
        msg = f"{path}: corrupt binary_compressed data ({exc})"
        raise InvalidInputError(msg) from None
    if len(plain) != raw:
        msg = f"{path}: binary_compressed block decompresses to {len(plain)} bytes, header declares {raw}"
        raise InvalidInputError(msg)
    offsets = np.cumsum([0] + [n * f[1].itemsize * f[2] for f in fields])
    out = np.empty((n, 3), dtype=np.float64)
    with np.errstate(invalid="ignore"):  # a signalling NaN warns on the cast; it stays NaN
        for c, name in enumerate(("x", "y", "z")):
            k = names.index(name)
            out[:, c] = np.frombuffer(plain, dtype=fields[k][1], count=n, offset=int(offsets[k]))
    return out


# ---------------------------------------------------------------------------------------------
# LAS / LAZ


_LAS_VLR_HEADER = 54  # bytes of a variable-length record's header
_LAS_EVLR_HEADER = 60  # bytes of an extended one's
_LAZ_MAX_CHUNK = 2**24  # points per LAZ chunk accepted (LASzip writes 50000)
# layers of each LAZ 1.4 item type in a layered chunk (Byte14: one per extra byte)
_LAZ_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}
# bytes of each one's first point, stored whole at a chunk's start: its type's, whatever size
# the laszip record gives it (as lazrs reads them; Byte14: the record's size)
_LAZ_FIRST_POINT = {10: 30, 11: 6, 12: 8, 13: 29}


def _library_failure(exc: BaseException) -> bool:
    """Whether ``exc`` is laspy's or lazrs' way of refusing a file: any Exception, or the
    PanicException pyo3 makes of a Rust panic in lazrs ("capacity overflow"), which derives from
    BaseException; interrupts and exits are not."""
    return isinstance(exc, Exception) or type(exc).__name__ == "PanicException"


def _check_las_records(path: Path, laz: bool) -> tuple[int, str] | None:
    """Refuse a LAS/LAZ header whose counts cannot fit in the file, before laspy reads it: laspy
    reads as many (extended) variable-length records as the header declares, past the end of the
    file if need be (a count of 4 billion takes hours). For a LAZ file whose chunk table was
    read, the most points it holds and how that was counted; else None."""
    size = path.stat().st_size
    head = _read_head(path, 247)
    if len(head) < 104 or not head.startswith(b"LASF"):
        return None  # laspy says what is wrong with it
    head = head.ljust(247, b"\0")  # laspy reads a truncated header's fields as if zero-padded
    header_size, points_at, nvlr = struct.unpack_from("<HII", head, 94)
    if nvlr * _LAS_VLR_HEADER > size - min(header_size, size):
        msg = (f"{path}: header declares {nvlr} variable-length records ({_LAS_VLR_HEADER} bytes each at "
               f"least), but the file holds {size} bytes")
        raise InvalidInputError(msg)
    if head[25] >= 4:  # LAS 1.4: extended records at the end of the file
        start, nevlr = struct.unpack_from("<QI", head, 235)
        if nevlr * _LAS_EVLR_HEADER > size - min(start, size):
            msg = (f"{path}: header declares {nevlr} extended variable-length records from byte {start} "
                   f"({_LAS_EVLR_HEADER} bytes each at least), but the file holds {size} bytes")
            raise InvalidInputError(msg)
    if not laz:
        return None
    with path.open("rb") as fh:
        return _check_laz_chunks(path, fh, size, header_size, points_at, nvlr)


def _check_laz_chunks(path: Path, fh: BinaryIO, size: int, header_size: int, points_at: int,
                      nvlr: int) -> tuple[int, str] | None:
    """Refuse the LAZ sizes lazrs allocates before it reads what they describe (the process
    aborts when the allocation fails, and when it does not, a 568-byte file took 4 GB resident):
    the chunk size of the laszip VLR (2^32 points), the count of the chunk table (2^30 entries
    of 16 bytes), the byte counts of its chunks (2 GB, filled), and in LAZ 1.4 layered chunks the
    byte sizes of the layers (2^31 bytes, filled), read where lazrs reads them. Returns the most
    points the chunk table holds (chunks times a fixed chunk size, or the sum of variable
    chunks' counts) with how it was counted, or None when the table was not read."""
    record = b""
    pos = header_size
    for _ in range(nvlr):
        fh.seek(pos)
        vlr = fh.read(_LAS_VLR_HEADER)
        if len(vlr) < _LAS_VLR_HEADER:
            break
        user, kind, length = vlr[2:18].split(b"\0")[0], *struct.unpack_from("<HH", vlr, 18)
        if user == b"laszip encoded" and kind == 22204:
            record = fh.read(length)
        pos += _LAS_VLR_HEADER + length
    if len(record) < 34 or points_at + 8 > size:
        return None  # lazrs says what is wrong with it
    # the record: compressor u16 (2 pointwise, 3 layered: lazrs goes by the items), coder u16, version u8 u8 u16, options u32, chunk size u32 (at 12),
    # special EVLRs i64 i64, item count u16 (at 32), items (type u16, size u16, version u16)
    (chunk,) = struct.unpack_from("<I", record, 12)
    (items,) = struct.unpack_from("<H", record, 32)
    if _LAZ_MAX_CHUNK < chunk < 0xFFFFFFFF:  # 0xFFFFFFFF: chunks of variable size
        msg = (f"{path}: the LAZ chunk size is {chunk} points, more than {_LAZ_MAX_CHUNK} "
               f"(LASzip writes 50000; the decompressor allocates a chunk's worth)")
        raise InvalidInputError(msg)
    fh.seek(points_at)  # the point data starts with the offset of the chunk table
    (table_at,) = struct.unpack("<q", fh.read(8))
    if table_at == -1:  # written by a stream: the offset is the file's last 8 bytes
        fh.seek(size - 8)
        (table_at,) = struct.unpack("<q", fh.read(8))
    if not 0 <= table_at <= size - 8:
        return None
    fh.seek(table_at)
    _, chunks = struct.unpack("<II", fh.read(8))
    if chunks > size:  # a chunk takes a byte of the file at least (its first point is stored whole)
        msg = (f"{path}: the LAZ chunk table at byte {table_at} declares {chunks} chunks, more than the "
               f"file's {size} bytes can hold")
        raise InvalidInputError(msg)
    fixed = chunk != 0xFFFFFFFF
    most = (int(chunks) * int(chunk), f"{chunks} chunks of {chunk} points") if fixed else None
    layout = [struct.unpack_from("<HH", record, 34 + 6 * k) for k in range(items)
              if 40 + 6 * k <= len(record)]
    # LAZ 1.4 items (layered whatever the compressor field says), of which lazrs reads the sizes
    layered = len(layout) == items and all(t in _LAZ_LAYERS or t == 14 for t, _ in layout)
    try:
        import lazrs

        fh.seek(points_at)
        table = lazrs.read_chunk_table(fh, lazrs.LazVlr(record))
    except BaseException as exc:  # lazrs refuses the table (or is not the backend): laspy will say so
        if _library_failure(exc):
            return most
        raise
    if not fixed:
        most = (sum(int(points) for points, _ in table), f"{len(table)} chunks of variable size")
    layers = sum(_LAZ_LAYERS.get(t, s) for t, s in layout)
    first_point = sum(_LAZ_FIRST_POINT.get(t, s) for t, s in layout)
    start = points_at + 8
    for k, (_, nbytes) in enumerate(table):
        # lazrs reads a chunk's bytes whole, into a buffer of the size the table gives it
        if nbytes > size - min(start, size):
            msg = (f"{path}: the LAZ chunk table gives chunk {k} at byte {start} {nbytes} bytes, but the "
                   f"file holds {size} bytes")
            raise InvalidInputError(msg)
        if layered:  # a chunk: its first point, a u32 point count, the layers' sizes, the layers
            fh.seek(start + first_point + 4)
            sizes = struct.unpack(f"<{layers}I", fh.read(4 * layers).ljust(4 * layers, b"\0"))
            if sum(sizes) > nbytes:
                msg = (f"{path}: LAZ chunk {k} at byte {start} declares {layers} layers of {sum(sizes)} "
                       f"bytes, but the chunk table gives it {nbytes} bytes")
                raise InvalidInputError(msg)
        start += nbytes
    return most


def _physical_memory() -> int | None:
    """Bytes of memory the machine has, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _check_point_count(path: Path, laz: bool, declared: int, record: int, start: int,
                       table: tuple[int, str] | None = None) -> None:
    """Refuse a declared point count the file cannot hold, before laspy allocates (and zeroes)
    ``declared * record`` bytes for it: LAS point records must all be in the file; LAZ ones must
    fit in the chunk ``table`` (the most points it holds, and how that was counted) when it was
    read, and in the machine's memory."""
    size = path.stat().st_size
    need = declared * record
    if not laz:
        avail = size - start
        if avail < need:
            msg = (f"{path}: header declares {declared} points, file holds {max(avail, 0) // record} "
                   f"({avail} bytes of point records at {record} bytes each, need {need})")
            raise InvalidInputError(msg)
        return
    if table is not None and declared > table[0]:
        msg = f"{path}: header declares {declared} points, but its chunk table holds {table[0]} at most ({table[1]})"
        raise InvalidInputError(msg)
    memory = _physical_memory()
    if memory is not None and need > memory:
        msg = (f"{path}: header declares {declared} points of {record} bytes, {need} bytes decompressed, more "
               f"than the {memory} bytes of memory this machine has")
        raise InvalidInputError(msg)


_LAS_CHUNK_POINTS = 1 << 20  # LAS/LAZ points decoded at once (their records: tens of MB)


def _read_las(path: Path) -> NDArray[np.float64]:
    """LAS/LAZ through laspy: the scaled coordinates ``X * scale + offset`` as float64."""
    laz = path.suffix.lower() == ".laz"
    try:
        import laspy
    except ImportError:
        need = ("pip install laspy lazrs (laspy, with the lazrs backend for .laz)" if laz
                else "pip install laspy")
        msg = f"{path}: reading {path.suffix.lower()} files needs the optional package laspy: {need}"
        raise InvalidInputError(msg) from None
    if laz and not laspy.LazBackend.detect_available():
        msg = f"{path}: reading .laz needs a LAZ backend for laspy: pip install lazrs"
        raise InvalidInputError(msg)
    table = _check_las_records(path, laz)
    parts: list[NDArray[np.float64]] = []
    try:
        with laspy.open(path) as reader:
            declared = int(reader.header.point_count)
            _check_point_count(path, laz, declared, int(reader.header.point_format.size),
                               int(reader.header.offset_to_point_data), table)
            scales = np.asarray(reader.header.scales, dtype=np.float64)
            offsets = np.asarray(reader.header.offsets, dtype=np.float64)
            # chunk by chunk, not reader.read(), which allocates the declared count's records
            # first: a LAZ whose header and chunk table both lie stops at its first missing
            # chunk, with the memory of what it holds (10^8 points claimed by 10: 375 MB resident, not 3.6 GB)
            for chunk in reader.chunk_iterator(_LAS_CHUNK_POINTS):
                part = np.empty((len(chunk), 3), dtype=np.float64)
                # a header's scale or offset near the float64 limit overflows to inf, as a file's
                # own inf reads: the caller drops non-finite points, no warning on the way
                with np.errstate(over="ignore", invalid="ignore"):
                    for c, raw in enumerate((chunk.X, chunk.Y, chunk.Z)):
                        part[:, c] = np.asarray(raw, dtype=np.float64) * scales[c] + offsets[c]
                parts.append(part)
    except InvalidInputError:
        raise
    except BaseException as exc:  # laspy raises LaspyException, ValueError, struct.error, ... for bad files
        if not _library_failure(exc):
            raise
        held = sum(len(p) for p in parts)
        got = f" after {held} of the {declared} points its header declares" if parts else ""
        msg = f"{path}: not a readable {path.suffix.lower()[1:].upper()} file{got} ({type(exc).__name__}: {exc})"
        raise InvalidInputError(msg) from None
    held = sum(len(p) for p in parts)
    if held != declared:
        msg = f"{path}: header declares {declared} points, file holds {held}"
        raise InvalidInputError(msg)
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(parts) if parts else np.empty((0, 3), dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# public


def read_points(path: str | Path) -> NDArray[np.float64]:
    """The (N, 3) float64 points of a file, in the file's own frame and order.

    Formats by suffix (case-insensitive): .npy (first 3 columns of a 2-D numeric array), .ply
    (ascii, binary little/big endian; the x, y, z of the vertex element), .pcd (ascii, binary,
    binary_compressed; fields x, y, z), .bin (KITTI velodyne, float32 x y z r), .xyz/.txt/.pts
    (whitespace-separated table, first 3 columns), .las/.laz (scaled coordinates, needs laspy).

    Rows with NaN or infinite coordinates are kept (the caller's preprocessing drops them).

    Raises :class:`InvalidInputError` for a missing, unreadable, empty, truncated or unsupported
    file, for a header whose point count disagrees with the body, and for a file without x/y/z.
    """
    p = existing_file(path)
    suffix = p.suffix.lower()
    if suffix == ".npy":
        pts = _read_npy(p)
    elif suffix == ".bin":
        pts = _read_kitti_bin(p)
    elif suffix in (".ply", ".pcd"):
        data = _read_bytes(p)
        head = data[:64]
        if suffix == ".ply":
            magic_ok = head.startswith(b"ply") and head[3:4] in (b"\n", b"\r", b" ", b"\t")
        else:
            magic_ok = head.lstrip().startswith((b"#", b"VERSION", b"FIELDS"))
        if not magic_ok:
            msg = f"{p}: not a {suffix[1:].upper()} file (header starts {head[:16]!r})"
            raise InvalidInputError(msg)
        pts = _read_ply(p, data) if suffix == ".ply" else _read_pcd(p, data)
    elif suffix in (".xyz", ".txt", ".pts"):
        pts = _read_text(p)
    elif suffix in (".las", ".laz"):
        pts = _read_las(p)
    else:
        msg = f"{p}: unsupported file type {suffix or '(none)'}; use one of {', '.join(POINT_SUFFIXES)}"
        raise InvalidInputError(msg)
    if pts.shape[0] == 0:
        msg = f"{p}: the file holds no points"
        raise InvalidInputError(msg)
    log.debug("read %d points from %s", pts.shape[0], p)
    return np.ascontiguousarray(pts)


def write_points(path: str | Path, points: ArrayLike) -> None:
    """Write (N, 3) points (any frame; written as given) so that :func:`read_points` returns them
    bit for bit.

    * ``.ply``: binary little endian, ``element vertex N`` with ``property double x/y/z`` (float64).
    * ``.pcd``: PCD v0.7, ``FIELDS x y z``, ``SIZE 8 8 8``, ``TYPE F F F`` (float64), ``DATA binary``,
      WIDTH N, HEIGHT 1 (unorganised).
    * ``.npy``: a float64 (N, 3) array.

    Raises :class:`InvalidInputError` for another suffix, for input that is not a non-empty
    (N, 3) array of finite numbers, or when the file cannot be written.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in WRITE_SUFFIXES:
        msg = f"{p}: cannot write {suffix or '(no suffix)'} files; use one of {', '.join(WRITE_SUFFIXES)}"
        raise InvalidInputError(msg)
    arr = np.asarray(points)
    if not (np.issubdtype(arr.dtype, np.number) and not np.issubdtype(arr.dtype, np.complexfloating)):
        msg = f"{p}: points must be a real numeric array, got dtype {arr.dtype}"
        raise InvalidInputError(msg)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        msg = f"{p}: points must have shape (N, 3) with N >= 1, got {arr.shape}"
        raise InvalidInputError(msg)
    pts = np.ascontiguousarray(arr, dtype="<f8")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        msg = (f"{p}: {int(bad.sum())} of {pts.shape[0]} points have NaN or inf coordinates "
               f"(first at row {int(np.argmax(bad))}); drop them before writing")
        raise InvalidInputError(msg)
    n = pts.shape[0]
    if suffix == ".ply":
        head = ("ply\nformat binary_little_endian 1.0\ncomment written by scanreg\n"
                f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\nend_header\n")
    elif suffix == ".pcd":
        head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\n"
                f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
                "DATA binary\n")
    try:
        with p.open("wb") as fh:
            if suffix == ".npy":
                np.save(fh, pts, allow_pickle=False)
            else:
                fh.write(head.encode("ascii"))
                fh.write(pts.tobytes())
    except OSError as exc:
        msg = f"{p}: cannot write ({exc.strerror})"
        raise InvalidInputError(msg) from None
    log.debug("wrote %d points to %s", n, p)
