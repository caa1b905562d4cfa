"""Regression tests for the findings of the fuzzers (``python -m fuzz``, ``fuzz/README.md``) and
of the review that wrote their contract: each input that crashed, hung, allocated without bound or
was accepted when it should not be, with the exact bytes, now refused with a message that names
the numbers.

Bytes marked "fuzzer" are the inputs atheris saved when run on the code before the fix (larger
ones zlib-compressed); bytes marked "handcrafted" are the smallest file with the defect, where
the finding came from review or the fuzzer's file was not kept. The last four tests are findings in
service/protocol.py, fixed after the fuzzing (see the end of this file).
"""

from __future__ import annotations

import base64
import io
import math
import re
import zlib
from pathlib import Path

import numpy as np
import pytest

from registration.data.catalogue import load_manifest
from registration.data.loaders import read_3dmatch_overlaps, read_eth_poses, read_kitti_times, read_tum_poses
from registration.errors import InvalidInputError
from registration.io import read_points
from registration.pipeline import RegistrationConfig


def _b64(*parts: str) -> bytes:
    return base64.b64decode("".join(parts))


def _unzip(*parts: str) -> bytes:
    return zlib.decompress(base64.b64decode("".join(parts)))


def _npy_header(shape: tuple[int, ...], descr: str = "<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------------------
# the inputs the fuzzers saved (see each test for what the code did with them)

NPY_ZIP_ARCHIVE = _b64(
    "UEsFBlBZAQB2BXsnZGVzY3InOiAnPGYsIzMpLCB9AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAICAgICAgICDh39/fICAg"
    "ICAgICAgICAgICAgICAjICAgCgAACQAAAOA/AAD0vwAAAIUAAAhA"
)  # 111 bytes
NPY_HEADER_MIXED_KEYS = _b64(
    "k05VTVBZAQB2AHsnZGVzY3InOiAnPGY4JywgJ2ZvcnRyYW5fb3JkZXInOjEwMDAwMDAwMDAwMCwgMzogKDAsIDMpLCB9ICAg"
    "ICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgIAoAAAAAAADgPwAAACAnPGYAAAAAAAhA"
)  # 150 bytes
NPY_HEADER_TOKENIZE = _b64(
    "k05VTVBZAQB2AHsnZGVzY3InOiAnPGY4JywgJ2ZvcnRyYW5fb3JkZXInOiBGYWxzZSwgJ3MgMyksIH0gICAgICAgICAgICAg"
    "ICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgICAgCgAAAAAAAOA/AAAAAAAA9L8AAAAAAAAIQA=="
)  # 142 bytes
PLY_SUPERSCRIPT_COUNT = _b64(
    "cGx5IDEuMApjb21tZW50IHNjYW5kCmVsZW1lbnQgdmVydGV4ILIKcHJvcGVydHkgZmxvYXQgeApwcm9wZXF0eSBmbG9hdCB5"
    "CnByb3BlcnR5IGZsb2F0IHoKcHJvcGVydHkgdWNoYXIgaW50ZW5zaXR5CmVuZF9oZWFkZXIKMTMuNVxcXFxcXDcgMzkuNzIx"
    "Mzc4cGx5CmZvcm1hdCBhc2NpaSAxLjAK"
)  # 168 bytes
PCD_SUPERSCRIPT_COUNT = _b64(
    "IyAuUENEICA4djAuNyAtIFBvaW50IENsb3VkIERhdGEgZmlsZSBmb3JtYXQKJFZFUlNJT04gMC43CkZJRUxEUyBpbnRlbnNp"
    "dHkgeCB5IHogbm9ybWFsClNJWkUgNCA0IDQgNCA0ClRZUEUgVSBGIEYgRiBGCkNPVU5UIDEgMSCyMSAxIDMKV0lEVEggOApI"
    "RUlHSFRiaW5hcnlfY29tcHNyc2VlZCAxClZJRVdQT0lOVFMgOApEQVRBIGJpbmFyeQoAABonSEGx4h5CbozcQQAAAAAAAAAA"
    "AACAPwcAkdXbwfLdnwAAAAAAgD8="
)  # 236 bytes
LAS_VLR_COUNT = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQJPVEhFUgAAAAAAAAAAqAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA"
    "AAAAAAAAAAAAAAAAAAAAAAAAXAEmJiYmJiYmJiYmJuoH4wDjAAAAAAAAAAMiAAEAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAPyp"
    "8dJNYlA//Knx0k1iUD97FK5H4XpAAAAAAABIf0AAAAAAAEA1wAAAAAANAEA1wAAAAAAAABhAAAAXAAAAGED0AQAAHvv//ywB"
    "AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD"
)  # 240 bytes
LAS_EVLR_COUNT = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQRPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAC0A"
    "AAABBgAAAAAAAAAAAAAAAAAAXAHqB3cBdwEAAAAAAAAGHgAAAAAA//////////9IRVIAAAAAAAAAAAAAAAAAAAAAAAAAAABs"
    "YXNweSAxLjcuMAAAKioqKioqKioqKioqKioqAAAAAAAAAAAAAAAAAFwB6gd3AXcBAAAAABhAAAAAAAAAGEAAAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAEAAAAA/////wAAAAEAAAAAAABo"
)  # 246 bytes
LAZ_VLR_COUNT = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQJPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhAAAAAAAAAAAA/Knx"
    "0k1iUD/8qfHSTWJQP3sAAAAAXAHqB+MATQEAAAEAAExBTFNGAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA"
    "AAECT1RIRVIAgyIAAQAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA/Knx0k1iUD/8qfHSTWJQP3sUrkfheoQ/AAAAAABAf0AAAAAA"
    "AAAzwAAAAAAAAAhAAAAAAABIf0AAAAAAAEh/QAAAAAAAQDXAAAAAAABBUwAAQDXAAEYAAAAAABhAAA=="
)  # 346 bytes
LAZ_CHUNK_TABLE = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQJPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA"
    "AAAAAAAAAIAAAAAAAAAAAAAAXAHqB+MATQEAAAEAAACDIgABAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD8qfHSTWJQP/yp8dJN"
    "YlA/exSuR+F6hD8AAAAAAEB/QAAAAAAAADPAAAAAAAAACEAAAAAAAEh/QAAAAAAASH9AAAAAAABANcAAADoAAEA1wAAAAAAA"
    "ABhAAAAAAAAAGEAAAGxhc3ppcCBlbmNvZGVkAAC8VjQAaHR0cDovL2xhc3ppcC5vcmcAAAAAAAAAAAAAAAAAAAACAAAAAgIA"
    "AAAAAABQwwAA/////////////////////wMABgAUAAIABwAIAAIACAAGAAIAewEAAAAAAAD0AQAAHvv//ywBAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAAAAAAAAQAAAAAAAAABAABweSAyLjc="
)  # 392 bytes
LAZ_CHUNK_SIZE = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQJPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA"
    "AAAAAAAAAAAAAAAAAAAAAAAAXAHqB+MATQEAAAEAAACDIgABAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD8qfHSTWJQP/yp8dJN"
    "YlA/exSuR+F6hD8AAAAAAEB/QAAAAAAAADTAAAAAAAAACEAAAAAAAEh/QAAAAAAASH9AAAAAAABANcAAAAAAAEA1wAAAAAAA"
    "ABhAAAAAAAAAGEAAAGxhc3ppcCBlbmNvZGVkAAC8VjQAaHR0cDovL2xhc3ppcC5vcmcAAAAAAAAAAAAAAAAAAAACAABodHRw"
    "Oi8vbGFzemlwLm9yZwAAAAAAAAAAAAD//wMABgAUAAIABwAIAAIACAAGAAIAewEAAAAAAAD0AQAAHvv//ywBAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAAAAAAAAQAAAAAAAAABAAAAMwYAAAA="
)  # 392 bytes
LAZ_RUST_PANIC = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQJPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA"
    "AAAAAAAAAAAAAAAAAAAAAAAAXAHqB+MATQEAAAEAAACDIgABAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD8qfHSTWJQP/yp8dJN"
    "YlA/exSuR+F6hD8AAAAAAEB/QAAAAAAAADTAAAAAAAAACEAAAAAAAEh/QAAAAAAASH9AAAAAAABANcAAAAAAAEA1wAAAAAAA"
    "ABhAAAAAAAAAGEAAAGxhc3ppcCBlbmNvZGVkAAC8VjQAaHR0cDovL2xhc3ppcC5vcmcAAAAAAAAAAAAAAAAAAAACAAAAAgIA"
    "AAAAAABQwwAA/////////////////////wMABgAUAAIABwAIAAIACAAGAAIAewEAAAAAAAD0AQAAHvv//ywBAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAAAAAAAAQAAAAAAAAABAAAAMQYAAAA="
)  # 392 bytes
LAZ_LAYER_SIZE = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQRPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA"
    "AAAAAAAAAAAAAAAAAAAAAAAAXAHqB3cB1QEAAAEAAACGHgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD8qfHSTWJQP/yp8dJN"
    "YlA/exSuR+F6hD8AAAAAAEB/QAAAAAAAADTAAAAAAAAACEAAAAAAAEh/QAAAAAAASH9AAAAAAABANcAAAAAAAEA1wAAAAAAA"
    "ABhAAAAAAAAAGEAAAAAAAAAAAAAAAAAAAAAAAAAAAAEAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA"
    "AAAAAAAAAAAAAAAAAAAAAABsYXN6aXAgZW5jb2RlZAAAvFYoAGh0dHA6Ly9sYXN6aXAub3JnAAAAAAAAAAAAAAAAAAAAAwAA"
    "AAICAAAAAAAAUMMAAP////////////////////8BAAoAHgADACsCAAAAAAAA9AEAAB77//8sAQAAAAAAAAAAAAAAAAAAAAAA"
    "AAAAAQAAAAAAAIAEAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAEAAAABAAAAAAAAAAEAAAA69wAAAA=="
)  # 568 bytes
# the same file with the laszip record's compressor field 2 (pointwise) instead of 3 (layered):
# lazrs decompresses Point14 items layered whatever that field says (found by CI, seed 1)
LAZ_LAYER_SIZE_POINTWISE = LAZ_LAYER_SIZE[:429] + b"\x02" + LAZ_LAYER_SIZE[430:]
# a Point14 item whose size the laszip record gives as 12318 bytes: the layer sizes were looked
# for past its end, where there were none, and lazrs, which reads the type's 30 bytes, found one
# of 2^32 - 2^16 bytes (found by a run of the CI's bounded fuzzing, seed 1)
LAZ_POINT14_SIZE = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQRPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA",
    "AAAAAAAAAAAAAAAjAAAAAAAAZgHqB3cB1QEAAAEAAACGHgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD8qfHSTWJQP/yp8dJN",
    "YlA/exSuR+F6hD8AAAAAAEB/QAAAAAAAADXAAAAAAAAACEAAAAAAAEh/QAAAAAAASH9AAAAAAABAMsAAAAAAAEA1wAAAAAAA",
    "ABhAAAAAAAAAGEAAAAAAAAAAAAAAAAAAAAAAAAAAAAEAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA",
    "AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA",
    "AAAAAAAAAAAAAAAAAAAAAABsYXN6aXAgZW5jb2RlZAAAvFYoAGh0dHA6Ly8BAAAAAAAAAXJnAAAAAAAAAAAAAAAAAAAAAwAA",
    "AAICAAAAAAAAUMMAAP////////////////////8BAAoAHjADACsCAAAAAAAA9AEAAB77//8sAQAAAAAAAAAAAAAAAAAAAAAA",
    "AAAAAQAAAAQAAAAEAAAAAAAAAAAAAAAAAAAAAAAAAAAA//////////8AAAEAAAABAAAAAAAAAAEAAAA69wAAAA==",
)  # 568 bytes
# handcrafted: a LAS 1.2 point format 3 file (pointwise) whose chunk table gives its one chunk
# 2 GB (lazrs.write_chunk_table): lazrs read the chunk into a buffer of that size, 2.1 GB resident
LAZ_CHUNK_BYTES = _b64(
    "TEFTRgAAAAAAAAAAAAAAAAAAAAAAAAAAAQJPVEhFUgAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAGxhc3B5IDIuNy4wAAAA",
    "AAAAAAAAAAAAAAAAAAAAAAAAZgHqB+MATQEAAAEAAACDIgABAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAD8qfHSTWJQP/yp8dJN",
    "YlA/exSuR+F6hD8AAAAAAEB/QAAAAAAAADTAAAAAAAAACEAAAAAAAEh/QAAAAAAASH9AAAAAAABANcAAAAAAAEA1wAAAAAAA",
    "ABhAAAAAAAAAGEAAAGxhc3ppcCBlbmNvZGVkAAC8VjQAaHR0cDovL2xhc3ppcC5vcmcAAAAAAAAAAAAAAAAAAAACAAAAAgIA",
    "AAAAAABQwwAA/////////////////////wMABgAUAAIABwAIAAIACAAGAAIAewEAAAAAAAD0AQAAHvv//ywBAAAAAAAAAAAA",
    "AAAAAAAAAAAAAAAAAAAAAQAAAAAAAAABAAAA97XoUXUAAAA=",
)  # 395 bytes
SERVICE_DTYPE_LIST = _b64(
    "U1JFRwEAAACNAAAAeyJraW5kIjoiYWxpZ24iLCJ0YXJnZXRfbWFwIjoic3RyZWV0XzEiLCJidWZmZXJzIjpbeyJuYW1lIjoi"
    "c291cmNlIiwiZW5jb2RpbmciOiJhcnJheSIsImR0eXBlIjoiPGY4IiwiZHR5cGUiOls4LDNdLCJvZmZzZXQiOjAsIm5ieXRl"
    "cyI6MTkyfV19AAAAQOMEKUAAAAAgVtxDQAAAAMCNkTtAAAAAILJ6O8AAAABAvvszwAAAAOB7rUJAAAAAoJq8SMAAAABAuQ9A"
    "QAAAAED6tD1AAAAAAOymCcAAAADAXrIzwAAAAOBNKDbAAAAAoFaDOMAAAACgL/gVwAAAACDeG90/AAAAACFmFUAAAABgZ8ZI"
    "QAAAACAlRD1AAAAAoJNvKEAAAACgsHJIQAAAAOAYeDzAAAAAQEn9QMAAAAAgB4ImQAAAAOCKzUbA"
)  # 345 bytes
MANIFEST_NOT_UTF8 = _unzip(
    "eNqtV9tu20YQfedXDPRiKRApWk7S1G7aOHbjGHEMwXYDFIYhrMiRtBa5y+4uLUuuf6Zf2pldUVbkFM1D+CBRe5nLmTMX2WyK"
    "pYC3sBspUSK9tMb1ctmKnHSF//np9OrqFHSuS3RmsQ9fsND5QiF8PD6LX7/8HWwmlG1FOdrMyMpJrfhaqxX1+2DxrxpVhhb0"
    "GARkwsSlrpXD/Lmcthjp2sFuP51BpaVylm6w8C7spvBx2QGpQKgchCERefRJmMKaeooHMPErsTO1m9JdS/raJ4PL3un5ZQfG"
    "2mzYkabxbprA1RTB4ERaZ4Q3eUTb01KYGVkafTg6+dA7PrkAJ2Z0pxLSkDEOChTWsTUliEoYB2Ojy03hb0g4tB1a1+myqvQV"
    "/TJCqo63PH0dpz9F7TtRyNyrpVNzSTY7Mic4AcEJg2OpCKXRAk6PBgnDOaUIVGLigzJ1rrL7vd58Pk+yu0KObKLQ9UiosOhs"
    "byadkz0kRcMmckk1rVpRoUWOhkX4I7QgM1TWCz06gvd/xudH8eUh7CXpem+otPMHlFZxpssSTSZFATVd06pYPB2sTbFpXWaQ"
    "vLxDvqOVTbSZ9FZHbW+0iFUWW9EjVb1WJKrK6PuhlUuv6k0KJ+9b0R0aOZaEw1sYi8LiaiETGzQ7zHODlmMuDHokq3pEaiAw"
    "N9dzxV5DIdWMzlhCPMdiEU7ZKeYHQA6uz5EyH1U3lTYqRTalOEBbaWKfQ0Mog8go1iRmisqrK4WSYwo5zFm4IVxRdZKV+kaL"
    "JSVAyZbNbF3aLlgdEZzobZ4QRurAy/L+S+vfAySyFI5xRk4hXl7JJSYQk5ok8nh1KcGICytG78JnWgnZ8JLeO55FUSZdg97O"
    "zk70TirSkiHmUk3swwnKCZp+uts/+jK46EYAguhIGUTPW3g4VIQ1eRmOeU4PprKQFZyhWvrfF4KyoYA/DFGxVo8sItSSRgQ5"
    "POfkE/nC5+Zh7bTSVBYsHBt5R2b85tPzwTv6CF+kZXPfrxP0spYOveCR1rOmUD0caTVGw4lIaMGRLquaAtZc96YK5/4xCi6I"
    "kRMlPQpt9rPjpS1QeD+9mQzBY/QYMUbR9fVYFmhvbqIthtu9BOuYGE1JXsS7iSjFUisxtwlxvifuJnHIRE7MdSYOfZSSpaR8"
    "xHu6mTmSSXmP20U0HHT3DtqDNB7sUXwp+QRQxG4x41PEpCtO5zUR4l/5UBrqjZMlWn+/wqci2PrhDnmSfY9D3yjUxOqt6vzj"
    "7WvQ+R4TOcXWvcn3tqYz+RzrHMAYXTb1lc/n45iagwM31+BtDgU9jv0+8zu4KQpKYfasEAsSdhMZrdmE1qpmU8c1iKuStlrr"
    "ESnX2PTOz3uNH/TOTzKijgjByH2qb44yIUaVS6FgTLXM7fWhfd+FRReWXW4pBZFGkDBqOwwMEnvWxBkb4ta2wicCbj6DNEmI"
    "jMwwIl977/5l9zkBt0U9cXHz8atOlJXl7m4pMVVOVnG585Ql10iQh5CEPLv+9Gx2z+42o0KbanHoK/SRv25w7z0Z+eIJ3xcM"
    "basL3zy1BmXzQDDxhV++oTAHe4benpsoMGNT7eb5/9VDArShPsD0YGgKuYHPvmfhbh9UXY7Q2KZPGD2PS3FLDKQAwfUF/A3u"
    "BtqbU08SEpdr8dDnTcjkTiuiOFBP2uiyZ6xyxq1pMJzR2tWQo9xOO+F71glmFDh2TZXizCb7+JZab8arTU+39ZG0G3EP5kNf"
    "EzKBQziTx4cXfgjbJ7W8P5Th65YMkequfWU68M6/DYaSXwe09Y7JWQpiVpgmo0bZLbdyHd7lagBjHj+voatBANd82rGwjopv"
    "pzwa2RVE3LRWU+fXw5zkmIx5lssxkyHzGJOqEEzRNiaTZKOUeMe/KozE4s5B9O151a5mRZAuuELzYtfn5iVN9hTCzPfRHdsM"
    "xpf1Z9Hxc0ep6YOmmZpkYpgOrp0uKDzMQC5RYVQY5jghH18lKRUpqjVFWC1pLU1eR1bXJvOli+dm6qhTvQCek4oEqI3+HHoR"
    "j9NbW/2UWPOfw3UXeI7enq4D5CvEL5HmQZpEySBKhkpUTP8A5wnqK7aVEwdNFz5e4OQcXQcy/v9B/yxYL0+DAVUaHHI2YsO/"
    "CI2h5PkF+mwRedDAAc3GK2BgdCC3ZT57671HB7SwoBlR+lZBMJMiWxeOp2brsf4XmQF7gQ=="
)  # 3451 bytes


# ---------------------------------------------------------------------------------------------
# .npy


def test_npy_that_is_a_zip_archive(tmp_path: Path) -> None:
    """fuzzer (points_npy): np.load opened it as an .npz, zipfile.BadZipFile escaped; a valid .npz
    named .npy came back as an NpzFile (AttributeError on .ndim)."""
    with pytest.raises(InvalidInputError,
                       match=r"not a \.npy file \(starts with b'PK\\x05\\x06PY', .*zip archive"):
        read_points(_write(tmp_path, "a.npy", NPY_ZIP_ARCHIVE))


def test_npy_header_whose_keys_mix_types(tmp_path: Path) -> None:
    """fuzzer (points_npy): a header dict with an int key (``3: (0, 3)``) made numpy's
    ``sorted(d.keys())`` raise TypeError, which escaped."""
    with pytest.raises(InvalidInputError, match=r"not a readable \.npy array \(header: TypeError"):
        read_points(_write(tmp_path, "a.npy", NPY_HEADER_MIXED_KEYS))


def test_npy_header_that_tokenize_cannot_read(tmp_path: Path) -> None:
    """fuzzer (points_npy): numpy re-parses a bad header with tokenize, whose TokenError escaped."""
    with pytest.raises(InvalidInputError, match=r"not a readable \.npy array \(header: TokenError"):
        read_points(_write(tmp_path, "a.npy", NPY_HEADER_TOKENIZE))


def test_npy_header_length_beyond_the_file(tmp_path: Path) -> None:
    """fuzzer (points_npy, the CI run with seed 1): a format 3.0 header length of 1.4 GB; numpy
    reads (allocates) that much before it checks the length: MemoryError under the 1 GiB cap."""
    with pytest.raises(InvalidInputError, match=r"\.npy header of 1431212836 bytes declared at byte 8, "
                                                r"the file holds 17$"):
        read_points(_write(tmp_path, "a.npy", b"\x93NUMPY\x03\x00$\x93NUMPY\x01 "))


def test_npy_header_claiming_10_to_the_11_rows(tmp_path: Path) -> None:
    """handcrafted (review): np.load allocated the declared 2.4 TB before reading: MemoryError (and
    a 480 MB allocation for a 2*10^7-row claim in a 176-byte file)."""
    data = _npy_header((10**11, 3)) + bytes(48)
    with pytest.raises(InvalidInputError, match=r"shape \(100000000000, 3\) and dtype float64 "
                                                r"\(2400000000000 bytes\), the file holds 48 bytes"):
        read_points(_write(tmp_path, "a.npy", data))


def test_npy_dimension_beyond_int64(tmp_path: Path) -> None:
    """handcrafted (found by the 200,000-run fuzz, whose file was not kept): a zero-size shape with
    a dimension of 10^23 passed the size check and numpy's int64 element count raised
    OverflowError."""
    with pytest.raises(InvalidInputError,
                       match=r"shape \(0, 100000000000000000000000\), a dimension outside"):
        read_points(_write(tmp_path, "a.npy", _npy_header((0, 10**23))))


@pytest.mark.parametrize("values", [np.array([[1 + 2j, 3, 4]]), np.array([[1, 2, 3]], dtype="m8[s]")])
def test_npy_of_complex_or_timedelta_values(tmp_path: Path, values: np.ndarray) -> None:
    """handcrafted (review): complex values lost their imaginary part with only a ComplexWarning,
    timedeltas their unit."""
    path = tmp_path / "a.npy"
    np.save(path, values, allow_pickle=False)
    pattern = rf"array dtype {re.escape(str(values.dtype))} is not an integer or floating-point type"
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(path)


# ---------------------------------------------------------------------------------------------
# PLY and PCD counts


def test_ply_element_count_in_superscript_digits(tmp_path: Path) -> None:
    """fuzzer (points_ply): 'element vertex \\xb2' (latin-1 superscript two): str.isdigit accepts
    it, int() raised ValueError."""
    with pytest.raises(InvalidInputError, match=r"line 3: expected 'element <name> <count>' \(count: at most "
                                                r"18 digits\), got 'element vertex \u00b2'"):
        read_points(_write(tmp_path, "a.ply", PLY_SUPERSCRIPT_COUNT))


def test_pcd_count_in_superscript_digits(tmp_path: Path) -> None:
    """fuzzer (points_pcd): 'COUNT 1 1 \\xb21 1 3': int('\u00b21') raised ValueError."""
    with pytest.raises(InvalidInputError, match=r"line 6: field 'y' has COUNT '\u00b21', need 1 or more"):
        read_points(_write(tmp_path, "a.pcd", PCD_SUPERSCRIPT_COUNT))


@pytest.mark.parametrize(("name", "data", "pattern"), [
    ("a.ply", b"ply\nformat ascii 1.0\nelement vertex " + b"1" * 4301
     + b"\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n",
     r"line 3: expected 'element <name> <count>' \(count: at most 18 digits\)"),
    ("a.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH " + b"1" * 4301
     + b"\nHEIGHT 1\nDATA ascii\n1 2 3\n",
     r"line 6: WIDTH must be one non-negative integer of at most 18 digits"),
])
def test_counts_of_more_than_4300_digits(tmp_path: Path, name: str, data: bytes, pattern: str) -> None:
    """handcrafted (review): int() refuses strings of more than 4300 digits with ValueError."""
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(_write(tmp_path, name, data))


def test_pcd_header_claiming_110_billion_points(tmp_path: Path) -> None:
    """handcrafted (the fuzzer found it, 'POINTS 110000000000', before its files were kept): the
    (N, 3) output was allocated before the body was checked: MemoryError for 2.4 TiB."""
    data = (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 110000000000\nHEIGHT 1\n"
            b"POINTS 110000000000\nDATA ascii\n1 2 3\n")
    with pytest.raises(InvalidInputError, match=r"header declares 110000000000 points, file holds 1$"):
        read_points(_write(tmp_path, "a.pcd", data))


# ---------------------------------------------------------------------------------------------
# LAS / LAZ (laspy, lazrs)


@pytest.mark.parametrize(("name", "data", "pattern"), [
    ("a.las", LAS_VLR_COUNT, (r"header declares 3928368678 variable-length records \(54 bytes each at "
                              r"least\), but the file holds 240 bytes")),
    ("a.las", LAS_EVLR_COUNT, (r"header declares 6815744 extended variable-length records from byte "
                               r"16777216 \(60 bytes each at least\), but the file holds 246 bytes")),
    ("a.laz", LAZ_VLR_COUNT, r"header declares 1275068417 variable-length records"),
])
def test_las_record_counts_beyond_the_file(tmp_path: Path, name: str, data: bytes, pattern: str) -> None:
    """fuzzer (points_las, points_laz): laspy reads as many records as the header declares, past
    the end of the file: hours for 4 billion (the fuzzer's 10 s timeout)."""
    pytest.importorskip("laspy")
    if name.endswith(".laz"):
        pytest.importorskip("lazrs")
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(_write(tmp_path, name, data))


@pytest.mark.parametrize(("data", "pattern"), [
    (LAZ_CHUNK_TABLE, (r"the LAZ chunk table at byte 379 declares 1879048193 chunks, more than the file's "
                       r"392 bytes can hold")),
    (LAZ_CHUNK_SIZE, r"the LAZ chunk size is 1885960819 points, more than 16777216"),
    # (this one made lazrs panic, "capacity overflow", before its chunk's byte count was checked)
    (LAZ_RUST_PANIC, (r"the LAZ chunk table gives chunk 0 at byte 341 18446744073709551573 bytes, but the "
                      r"file holds 392 bytes")),
    (LAZ_LAYER_SIZE, (r"LAZ chunk 0 at byte 477 declares 9 layers of 2147483652 bytes, but the chunk table "
                      r"gives it 78 bytes")),
    (LAZ_LAYER_SIZE_POINTWISE, r"LAZ chunk 0 at byte 477 declares 9 layers of 2147483652 bytes"),
    (LAZ_POINT14_SIZE, (r"LAZ chunk 0 at byte 477 declares 9 layers of 8589934598 bytes, but the chunk table "
                        r"gives it 78 bytes")),
    (LAZ_CHUNK_BYTES, (r"the LAZ chunk table gives chunk 0 at byte 341 2000000000 bytes, but the file holds "
                       r"395 bytes")),
])
def test_laz_files_that_broke_lazrs(tmp_path: Path, data: bytes, pattern: str) -> None:
    """fuzzer (points_laz): lazrs allocated the declared chunk table (2^30+ entries of 16 bytes) or
    a chunk of 1.9 billion points and the process aborted ("memory allocation of ... bytes
    failed", under the fuzzer's 1 GiB cap; a machine without the cap tries 30 GB); another file
    made it panic, and pyo3's PanicException (a BaseException) escaped; in a LAZ 1.4 (layered) chunk
    a layer size of 2^31 bytes made lazrs allocate and fill 2 GiB (2.1 GB resident, then an
    error) for a 568-byte file (found by the CI run itself, seed 1), and one of 2^32 - 2^16 bytes
    4 GB, where an item's size in the laszip record was not its type's; a chunk table that gave
    a chunk 2 GB made lazrs read it into a buffer of that size (2.1 GB resident)."""
    pytest.importorskip("laspy")
    pytest.importorskip("lazrs")
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(_write(tmp_path, "a.laz", data))


# ---------------------------------------------------------------------------------------------
# pose and time files


def test_kitti_times_not_finite(tmp_path: Path) -> None:
    """fuzzer (kitti_times): '-inf' was returned as a time."""
    with pytest.raises(InvalidInputError, match=r"times.txt line 1: time '-inf' is not a finite number"):
        read_kitti_times(_write(tmp_path, "times.txt", b"-inf"))


@pytest.mark.parametrize(("data", "pattern"), [
    (b"0,1,4.,", r"line 1: overlap 4. is not a fraction in \[0, 1\]"),  # fuzzer (overlaps_3dmatch)
    (b"inf,1,0.5\n", r"line 1: fragment numbers must be integers, got inf and 1"),  # handcrafted
    (b"0,1,nan\n", r"line 1: overlap nan is not a fraction in \[0, 1\]"),  # handcrafted
])
def test_3dmatch_overlaps_out_of_range(tmp_path: Path, data: bytes, pattern: str) -> None:
    with pytest.raises(InvalidInputError, match=pattern):
        read_3dmatch_overlaps(_write(tmp_path, "gt_overlap.log", data))


def test_tum_timestamp_not_finite(tmp_path: Path) -> None:
    """handcrafted (review): a NaN timestamp was returned."""
    with pytest.raises(InvalidInputError, match=r"line 1: timestamp 'nan' is not a finite number"):
        read_tum_poses(_write(tmp_path, "traj.txt", b"nan 0 0 0 0 0 0 1\n"))


@pytest.mark.parametrize(("row", "pattern"), [
    ("inf, 0", r"line 2: poseId 'inf' is not an integer"),  # int(inf): OverflowError
    ("nan, 0", r"line 2: poseId 'nan' is not an integer"),  # int(nan): ValueError
    ("3, nan", r"line 2: timestamp 'nan' is not a finite number"),  # returned
])
def test_eth_pose_id_and_timestamp_not_finite(tmp_path: Path, row: str, pattern: str) -> None:
    """handcrafted (review)."""
    head = "poseId, timestamp, " + ", ".join(f"T{r}{c}" for r in range(4) for c in range(4))
    identity = ", ".join(str(v) for v in np.eye(4).ravel())
    with pytest.raises(InvalidInputError, match=pattern):
        read_eth_poses(_write(tmp_path, "pose_scanner_leica.csv", f"{head}\n{row}, {identity}\n".encode()))


# ---------------------------------------------------------------------------------------------
# configuration and manifests


@pytest.mark.parametrize(("build", "pattern"), [
    (lambda: RegistrationConfig.model_validate_json(b""),  # fuzzer (config_json): the empty input
     r"invalid RegistrationConfig: value: invalid JSON: EOF while parsing a value"),
    (lambda: RegistrationConfig.model_validate([1]),  # handcrafted
     r"invalid RegistrationConfig: value: input should be a valid dictionary"),
    (lambda: RegistrationConfig.model_validate({"voxel_size": -1, "global": {"x": 1}}),  # handcrafted
     (r"^invalid RegistrationConfig: voxel_size: input should be greater than 0, got -1; "
      r"global: invalid GlobalConfig: x: unknown option$")),
    (lambda: RegistrationConfig.model_validate_strings({"voxel_size": "a"}),  # handcrafted
     r"invalid RegistrationConfig: voxel_size: input should be a valid number"),
    (lambda: RegistrationConfig(voxel_size=math.inf),  # review: inf passed gt=0
     r"^invalid RegistrationConfig: voxel_size: input should be a finite number, got inf$"),
    (lambda: RegistrationConfig.model_validate_json(b'{"global": {"threshold": NaN}}'),  # review
     r"^invalid RegistrationConfig: global: invalid GlobalConfig: threshold: input should be a finite number, got nan$"),
])
def test_configuration_from_json_raises_the_projects_error(build: object, pattern: str) -> None:
    """pydantic's model_validate* bypass Settings.__init__: they raised pydantic's ValidationError
    (a ValueError, not a ScanregError). Validating a dict goes through __init__, whose error is
    raised as it is (no 'invalid RegistrationConfig: value: invalid RegistrationConfig' doubling)."""
    with pytest.raises(InvalidInputError, match=pattern):
        build()  # type: ignore[operator]


def test_manifest_not_utf8(tmp_path: Path) -> None:
    """fuzzer (manifest_toml): Path.read_text raised UnicodeDecodeError."""
    with pytest.raises(InvalidInputError,
                       match=r"fuzz.toml: the manifest is not UTF-8 \(byte 0xa2 at offset 1265\)"):
        load_manifest(_write(tmp_path, "fuzz.toml", MANIFEST_NOT_UTF8))


def test_manifest_nesting_too_deep(tmp_path: Path) -> None:
    """handcrafted (review): tomllib parses nested arrays recursively: RecursionError."""
    with pytest.raises(InvalidInputError, match=r"not valid TOML: arrays or inline tables nest too deeply"):
        load_manifest(_write(tmp_path, "fuzz.toml", b"a = " + b"[" * 2000))


# ---------------------------------------------------------------------------------------------
# service/protocol.py (fixed: isinstance checks before the lookups, RecursionError caught,
# an iterative depth)


def test_service_request_with_a_list_as_buffer_dtype() -> None:
    """fuzzer (service_request, the 200,000-run, after 88,030 inputs): a buffer descriptor whose
    "dtype" is a JSON list ([8, 3]) makes ``dtype not in DTYPES`` (a dict) raise TypeError
    (unhashable type: 'list'); so does a list or object as "name", in decode_scan too. The fix
    belongs in service/protocol.py (isinstance checks before the lookups); this test then passes,
    and strict=True says to drop the marker."""
    from service.errors import ProtocolError
    from service.protocol import decode_request

    with pytest.raises(ProtocolError, match=r"dtype \[8, 3\] is not one of"):
        decode_request(SERVICE_DTYPE_LIST)


def test_service_reply_nested_too_deeply() -> None:
    """handcrafted (review; the service_reply target did not reach it in 1,000,000 inputs): a reply
    of 100,000 '[' makes json.loads raise RecursionError, which decode_reply lets through (it
    catches UnicodeDecodeError and ValueError; split_message, for requests, catches it)."""
    from service.errors import ProtocolError
    from service.protocol import decode_reply

    with pytest.raises(ProtocolError, match=r"reply is not UTF-8 JSON"):
        decode_reply(b"[" * 100_000)


def test_service_error_reply_nested_too_deeply() -> None:
    """handcrafted (review): decode_error, which is meant never to raise (anything that is not an
    error reply is code 'internal'), lets the same RecursionError through."""
    from service.protocol import decode_error

    assert decode_error(b"[" * 100_000)[0] == "internal"


def test_service_request_config_nested_400_deep() -> None:
    """handcrafted (review): a "config" of 400 nested arrays parses (json allows about 1,000
    levels), then _depth, which measures it before refusing more than 4 levels, recurses two
    frames a level: RecursionError from decode_request (986 bytes)."""
    from service.errors import ProtocolError
    from service.protocol import decode_request

    meta = ('{"kind":"align","target_map":"m","config":{"a":' + "[" * 400 + "]" * 400 + '},"buffers":'
            '[{"name":"source","encoding":"array","dtype":"<f8","shape":[1,3],"offset":0,"nbytes":24}]}')
    data = b"SREG\x01\x00\x00\x00" + len(meta).to_bytes(4, "little") + meta.encode() + bytes(24)
    with pytest.raises(ProtocolError, match=r"config nests deeper than 4 levels"):
        decode_request(data)
