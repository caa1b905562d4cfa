"""The wire format without a network: round trips, PointCloud2 CDR, every malformed message
refused with its code before anything large is allocated, and PROTOCOL.md's test vector."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration import RegistrationConfig
from service.errors import ProtocolError
from service.protocol import (
    HEADER_SIZE,
    MAGIC,
    Buffer,
    Limits,
    decode_error,
    decode_reply,
    decode_request,
    decode_scan,
    encode_align_request,
    encode_error,
    encode_map_put,
    encode_message,
    encode_reply,
    encode_scan,
    jsonable,
    peek_request_id,
)

from .test_service_support import pointcloud2

PROTOCOL_MD = Path(__file__).resolve().parents[1] / "service" / "PROTOCOL.md"

RNG = np.random.default_rng(11)
SRC = RNG.uniform(-5, 5, (50, 3))
TGT = RNG.uniform(-5, 5, (60, 3))


def test_align_round_trip_float64_is_exact() -> None:
    init = np.eye(4)
    init[:3, 3] = [1.0, 2.0, 3.0]
    raw = encode_align_request(SRC, TGT, init=init, config=RegistrationConfig(voxel_size=0.25, seed=4),
                               deadline_ms=1500, request_id="r-7")
    req = decode_request(raw, expect="align")
    assert np.array_equal(req.source, SRC) and np.array_equal(req.target, TGT)
    assert np.array_equal(req.init, init)
    assert req.config.voxel_size == 0.25 and req.config.seed == 4
    assert req.config_overrides == {"voxel_size": 0.25, "seed": 4}
    assert req.deadline_ms == 1500 and req.request_id == "r-7" and req.target_map is None


def test_align_float32_and_target_map() -> None:
    raw = encode_align_request(SRC, target_map="site.a-1", dtype="<f4",
                               config={"global": {"max_iterations": 500}, "refine": {"method": "gicp"}})
    req = decode_request(raw)
    assert req.source.dtype == np.float64
    assert np.array_equal(req.source, SRC.astype(np.float32).astype(np.float64))
    assert req.target is None and req.target_map == "site.a-1"
    assert req.config.global_.max_iterations == 500 and req.config.refine.method == "gicp"
    meta = json.loads(raw[HEADER_SIZE:HEADER_SIZE + struct.unpack_from("<I", raw, 8)[0]])
    assert meta["buffers"] == [{"name": "source", "encoding": "array", "dtype": "<f4", "shape": [50, 3],
                                "offset": 0, "nbytes": 600}]


@pytest.mark.parametrize("layout", ["padded", "xyz64"])
def test_pointcloud2_buffers_any_layout(layout: str) -> None:
    cloud = pointcloud2(SRC, stamp_ns=1_700_000_000_123_456_789, layout=layout)
    raw = encode_align_request(cloud, pointcloud2(TGT, layout=layout))
    req = decode_request(raw)
    want = SRC.astype(np.float32).astype(np.float64) if layout == "padded" else SRC
    assert np.array_equal(req.source, want)
    assert req.source_encoding == "pointcloud2" and req.target.shape == (60, 3)


def test_pointcloud2_nan_points_dropped_and_times_for_scans() -> None:
    pts = SRC.copy()
    pts[[3, 7]] = np.nan  # the holes of an organised cloud
    times = np.linspace(0.0, 0.1, 50)
    scan = decode_scan(pointcloud2(pts, stamp_ns=42, frame_id="os_sensor", times=times))
    assert scan.points.shape == (48, 3) and scan.stamp_ns == 42 and scan.frame_id == "os_sensor"
    assert scan.times is not None and scan.times.shape == (48,)
    own = decode_scan(encode_scan(SRC, stamp_ns=9, frame_id="lidar", times=times, dtype="<f8"))
    assert np.array_equal(own.points, SRC) and own.stamp_ns == 9 and np.array_equal(own.times, times)


def test_map_put_round_trip() -> None:
    raw = encode_map_put(TGT, map_id="corridor", config={"voxel_size": 0.3}, request_id="p1")
    req = decode_request(raw, expect="put_map")
    assert req.map_id == "corridor" and req.config.voxel_size == 0.3 and np.array_equal(req.points, TGT)


# ---------------------------------------------------------------------------------------------
# malformed messages


def _meta(**fields: Any) -> dict[str, Any]:
    return {"kind": "align", "target_map": "m", **fields}


def _with(meta: dict[str, Any], data: bytes = b"", version: int = 1, flags: int = 0, magic: bytes = MAGIC) -> bytes:
    text = json.dumps(meta).encode()
    return struct.pack("<4sHHI", magic, version, flags, len(text)) + text + data


_SRC_DESC = {"name": "source", "encoding": "array", "dtype": "<f8", "shape": [2, 3], "offset": 0, "nbytes": 48}
_SRC_BYTES = np.arange(6, dtype="<f8").tobytes()
_GOOD = _with(_meta(buffers=[_SRC_DESC]), _SRC_BYTES)


def _nan_bytes() -> bytes:
    a = np.arange(6, dtype="<f8")
    a[4] = np.nan
    return a.tobytes()


def _huge_cloud() -> bytes:
    # a PointCloud2 header announcing 2**32-1 x 2 points in a few bytes of data
    cdr = bytearray(pointcloud2(SRC[:2], layout="xyz64"))
    # height is the first u32 after the stamp (8 bytes) and frame_id (4 + len + NUL, aligned)
    pos = 4 + 8 + 4 + len("velodyne") + 1
    pos += (-(pos - 4)) % 4
    struct.pack_into("<II", cdr, pos, 0xFFFFFFFF, 2)
    return bytes(cdr)


_HUGE = _huge_cloud()

MALFORMED: list[tuple[str, bytes, str, str]] = [
    ("empty payload", b"", "bad_request", "truncated: 0 bytes"),
    ("short header", MAGIC + b"\x01\x00", "bad_request", "header alone needs 12"),
    ("wrong magic", _with(_meta(buffers=[]), magic=b"PCD2"), "bad_request", "magic b'PCD2'"),
    ("wrong version", _with(_meta(buffers=[]), version=7), "unsupported_version", "version 7"),
    ("flags set", _with(_meta(buffers=[]), flags=1), "bad_request", "flags are 0x0001"),
    ("metadata past the end", struct.pack("<4sHHI", MAGIC, 1, 0, 1000) + b"{}", "bad_request",
     "announces 1000 bytes of metadata, but only 2"),
    ("metadata not JSON", struct.pack("<4sHHI", MAGIC, 1, 0, 5) + b"{oops", "bad_request", "not valid JSON"),
    ("metadata not UTF-8", struct.pack("<4sHHI", MAGIC, 1, 0, 3) + b"\xff\xfe{", "bad_request", "not UTF-8"),
    ("metadata a list", _with([1, 2]), "bad_request", "must be a JSON object"),  # type: ignore[arg-type]
    ("NaN in JSON", struct.pack("<4sHHI", MAGIC, 1, 0, 27) + b'{"kind":"align","x":NaN }  ', "bad_request",
     "NaN is not valid JSON"),
    ("unknown kind", _with({"kind": "frobnicate"}), "bad_request", "kind 'frobnicate'"),
    ("unknown field", _with(_meta(buffers=[_SRC_DESC], colour="red"), _SRC_BYTES), "bad_request",
     "unknown field 'colour'"),
    ("no buffers", _with(_meta()), "bad_request", "'buffers' must be a list"),
    ("no source", _with(_meta(buffers=[])), "bad_request", "no 'source' buffer"),
    ("unknown buffer", _with(_meta(buffers=[{**_SRC_DESC, "name": "colours"}]), _SRC_BYTES), "bad_request",
     "name 'colours' is not a align buffer"),
    ("unknown buffer field", _with(_meta(buffers=[{**_SRC_DESC, "stride": 24}]), _SRC_BYTES), "bad_request",
     "unknown field 'stride'"),
    ("bad dtype", _with(_meta(buffers=[{**_SRC_DESC, "dtype": ">f8"}]), _SRC_BYTES), "bad_request",
     "dtype '>f8' is not one of <f4, <f8"),
    ("bad shape", _with(_meta(buffers=[{**_SRC_DESC, "shape": [2, 4]}]), _SRC_BYTES), "bad_request",
     "shape must be [N, 3]"),
    ("nbytes do not match the shape", _with(_meta(buffers=[{**_SRC_DESC, "nbytes": 40}]), _SRC_BYTES[:40]),
     "bad_request", "nbytes is 40, but shape [2, 3] of <f8 needs 48"),
    ("truncated data", _with(_meta(buffers=[_SRC_DESC]), _SRC_BYTES[:30]), "bad_request",
     "beyond the data section of 30 bytes"),
    ("trailing bytes", _with(_meta(buffers=[_SRC_DESC]), _SRC_BYTES + b"xx"), "bad_request",
     "holds 50 bytes, but the buffers end at byte 48"),
    ("overlapping buffers", _with({"kind": "align", "buffers": [_SRC_DESC, {**_SRC_DESC, "name": "target",
                                                                             "offset": 24}]},
                                  _SRC_BYTES + b"\0" * 24), "bad_request", "overlap"),
    ("NaN in a scan", _with(_meta(buffers=[_SRC_DESC]), _nan_bytes()), "bad_request",
     "1 of 2 rows hold NaN or inf (first at row 1)"),
    ("empty scan", _with(_meta(buffers=[{**_SRC_DESC, "shape": [0, 3], "nbytes": 0}])), "bad_request",
     "source is empty (0 points)"),
    ("too many points", _with(_meta(buffers=[{**_SRC_DESC, "shape": [10**12, 3], "nbytes": 24 * 10**12}])),
     "bad_request", "beyond the data section"),
    ("both target and target_map", _with(_meta(buffers=[_SRC_DESC, {**_SRC_DESC, "name": "target", "offset": 48}]),
                                         _SRC_BYTES * 2), "bad_request", "not both"),
    ("neither target nor target_map", _with({"kind": "align", "buffers": [_SRC_DESC]}, _SRC_BYTES), "bad_request",
     "needs a 'target' buffer or a 'target_map'"),
    ("bad map id", _with(_meta(buffers=[_SRC_DESC], target_map="a/b*"), _SRC_BYTES), "bad_request",
     "map id 'a/b*' is not 1-64 characters"),
    ("bad deadline", _with(_meta(buffers=[_SRC_DESC], deadline_ms=-5), _SRC_BYTES), "bad_request",
     "deadline_ms must be a positive number"),
    ("bad init", _with(_meta(buffers=[_SRC_DESC], init=[[1, 0, 0], [0, 1, 0]]), _SRC_BYTES), "bad_request",
     "init must be a 4x4 list"),
    ("init not rigid", _with(_meta(buffers=[_SRC_DESC], init=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                              [0, 0, 0, 1]]), _SRC_BYTES), "bad_request",
     "rotation is not orthonormal"),
    # JSON integers have no bound: 10**400 made float() raise OverflowError, answered 'internal'
    ("huge integer deadline", _with(_meta(buffers=[_SRC_DESC], deadline_ms=10**400), _SRC_BYTES), "bad_request",
     "deadline_ms must be a positive number of milliseconds, got 1000000"),
    ("huge integer in init", _with(_meta(buffers=[_SRC_DESC], init=[[10**400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                    [0, 0, 0, 1]]), _SRC_BYTES), "bad_request",
     "init must be a 4x4 list of numbers"),
    # integers past what Open3D takes failed in the worker, answered 'internal'
    ("config integer past its bound", _with(_meta(buffers=[_SRC_DESC], config={"features": {"normal_max_nn": 2**31}}),
                                            _SRC_BYTES), "bad_request",
     "normal_max_nn: input should be less than or equal to 1000, got 2147483648"),
    ("config integer of 401 digits", _with(_meta(buffers=[_SRC_DESC], config={"voxel_points": 10**400}), _SRC_BYTES),
     "bad_request", "voxel_points: input should be less than or equal to 100000000, got an integer of 401 digits"),
    ("unknown config option", _with(_meta(buffers=[_SRC_DESC], config={"voxel": 1}), _SRC_BYTES), "bad_request",
     "config: invalid RegistrationConfig: voxel: unknown option"),
    ("bad config value", _with(_meta(buffers=[_SRC_DESC], config={"voxel_size": -1}), _SRC_BYTES), "bad_request",
     "voxel_size: input should be greater than 0"),
    ("bad request id", _with(_meta(buffers=[_SRC_DESC], request_id=7), _SRC_BYTES), "bad_request",
     "request_id must be a string"),
    ("garbled CDR", _with(_meta(buffers=[{"name": "source", "encoding": "pointcloud2", "offset": 0, "nbytes": 7}]),
                          b"\x00\x01\x00\x00abc"), "bad_request", "bad PointCloud2 CDR"),
    ("CDR of another encapsulation", _with(_meta(buffers=[{"name": "source", "encoding": "pointcloud2",
                                                            "offset": 0, "nbytes": 8}]), b"\x00\x07\x00\x00abcd"),
     "bad_request", "encapsulation 0x0007"),
    ("CDR announcing too many points", _with(_meta(buffers=[{"name": "source", "encoding": "pointcloud2",
                                                              "offset": 0, "nbytes": len(_HUGE)}]), _HUGE),
     "too_large", "PointCloud2 of 8589934590 points exceeds the limit of 1000000"),
    ("a put_map sent to align", encode_map_put(SRC), "bad_request", "a put_map message was sent where a align"),
]


@pytest.mark.parametrize(("raw", "code", "pattern"), [c[1:] for c in MALFORMED], ids=[c[0] for c in MALFORMED])
def test_malformed_requests_are_refused_with_their_code(raw: bytes, code: str, pattern: str) -> None:
    with pytest.raises(ProtocolError, match=re.escape(pattern)) as info:
        decode_request(raw, expect="align")
    assert info.value.code == code


def test_the_good_message_of_the_table_decodes() -> None:
    req = decode_request(_GOOD)
    assert req.source.shape == (2, 3) and req.target_map == "m"


def test_limits_are_checked_before_decoding() -> None:
    limits = Limits(max_payload_bytes=4096, max_metadata_bytes=1024, max_points=10, max_map_points=20)
    big = encode_align_request(RNG.normal(size=(300, 3)), target_map="m")
    with pytest.raises(ProtocolError, match="payload of 7.* bytes exceeds the limit of 4096") as info:
        decode_request(big, limits)
    assert info.value.code == "too_large"
    with pytest.raises(ProtocolError, match="11 points exceed the limit of 10 points") as info:
        decode_request(encode_align_request(SRC[:11], target_map="m"), limits)
    assert info.value.code == "too_large"
    meta = _meta(buffers=[_SRC_DESC], request_id="x" * 100, config={"seed": 1})
    with pytest.raises(ProtocolError, match="metadata of .* bytes exceeds the limit of 100") as info:
        decode_request(_with(meta, _SRC_BYTES), Limits(max_metadata_bytes=100))
    assert info.value.code == "too_large"
    assert decode_request(encode_map_put(SRC[:15]), limits).points.shape == (15, 3)


def test_request_id_is_kept_in_errors() -> None:
    with pytest.raises(ProtocolError) as info:
        decode_request(_with(_meta(buffers=[_SRC_DESC], request_id="abc", colour=1), _SRC_BYTES))
    assert info.value.request_id == "abc"


def test_a_too_large_payload_keeps_its_request_id() -> None:
    # the payload is refused on its size alone; its header and metadata still name the request
    limits = Limits(max_payload_bytes=4096)
    big = encode_align_request(RNG.normal(size=(300, 3)), target_map="m", request_id="big-1")
    with pytest.raises(ProtocolError, match="payload of 7.* bytes exceeds the limit of 4096") as info:
        decode_request(big, limits)
    assert info.value.code == "too_large" and info.value.request_id == "big-1"
    meta = _meta(buffers=[_SRC_DESC], request_id="x" * 100, config={"seed": 1})
    with pytest.raises(ProtocolError, match="metadata of .* bytes exceeds the limit of 100") as info:
        decode_request(_with(meta, _SRC_BYTES), Limits(max_metadata_bytes=100))
    assert info.value.request_id is None  # a length past the limit is not trusted, not even to read the id


def _reader(raw: bytes, asked: list[int]) -> Any:
    def read(k: int) -> bytes:
        asked.append(k)
        return raw[:k]

    return read


_PEEK_META = _meta(buffers=[_SRC_DESC], request_id="p-1")
_PEEK_LEN = len(json.dumps(_PEEK_META).encode())
_NAN_META = b'{"request_id":"p-1","x":NaN}'

PEEK: list[tuple[str, bytes, Limits, str | None]] = [
    ("sound", _with(_PEEK_META, _SRC_BYTES), Limits(), "p-1"),
    ("a put_map", encode_map_put(SRC, request_id="m-1"), Limits(), "m-1"),
    ("no request_id", _GOOD, Limits(), None),
    ("empty payload", b"", Limits(), None),
    ("short header", MAGIC + b"\x01\x00", Limits(), None),
    ("wrong magic", _with(_PEEK_META, _SRC_BYTES, magic=b"PCD2"), Limits(), None),
    ("wrong version", _with(_PEEK_META, _SRC_BYTES, version=7), Limits(), None),
    ("flags set", _with(_PEEK_META, _SRC_BYTES, flags=1), Limits(), None),
    ("metadata past the end", struct.pack("<4sHHI", MAGIC, 1, 0, 1000) + b'{"request_id":"p-1"}', Limits(), None),
    ("metadata over the limit", _with(_PEEK_META, _SRC_BYTES), Limits(max_metadata_bytes=_PEEK_LEN - 1), None),
    ("metadata not JSON", struct.pack("<4sHHI", MAGIC, 1, 0, 5) + b"{oops", Limits(), None),
    ("metadata not UTF-8", struct.pack("<4sHHI", MAGIC, 1, 0, 3) + b"\xff\xfe{", Limits(), None),
    ("metadata a list", _with(["p-1"]), Limits(), None),  # type: ignore[arg-type]
    ("NaN in JSON", struct.pack("<4sHHI", MAGIC, 1, 0, len(_NAN_META)) + _NAN_META, Limits(), None),
    ("request_id a number", _with(_meta(buffers=[], request_id=7)), Limits(), None),
    ("request_id too long", _with(_meta(buffers=[], request_id="x" * 129)), Limits(), None),
]


@pytest.mark.parametrize(("raw", "limits", "want"), [c[1:] for c in PEEK], ids=[c[0] for c in PEEK])
def test_peek_request_id_reads_only_a_sound_header_and_metadata(raw: bytes, limits: Limits,
                                                                want: str | None) -> None:
    asked: list[int] = []
    assert peek_request_id(_reader(raw, asked), len(raw), limits) == want
    if len(raw) >= HEADER_SIZE:
        assert asked[0] == HEADER_SIZE
    mlen = struct.unpack_from("<I", raw, 8)[0] if len(raw) >= HEADER_SIZE else 0
    assert all(k <= HEADER_SIZE + mlen for k in asked) and len(asked) <= 2  # never the data section


def test_peek_request_id_never_reads_past_the_metadata_of_a_huge_payload() -> None:
    head = _with(_PEEK_META)  # header and metadata only: the 2**40 bytes said to follow are never asked for
    asked: list[int] = []
    assert peek_request_id(_reader(head, asked), 2**40) == "p-1"
    assert asked == [HEADER_SIZE, len(head)]
    # metadata past the bound of a peek (64 KiB) is not read, even within the metadata limit
    padded = _with(_meta(buffers=[], request_id="p-2", config={"pad": "x" * 70_000}))
    asked.clear()
    assert peek_request_id(_reader(padded, asked), 2**40) is None
    assert asked == [HEADER_SIZE]
    # a reader that cannot give the bytes (the transport refusing) is no id, not an error
    assert peek_request_id(lambda k: None, 2**40) is None
    assert peek_request_id(lambda k: head[:k - 1], 2**40) is None


def test_replies_and_errors() -> None:
    raw = encode_reply("align_result", {"fitness": np.float32(0.5), "nan": float("nan"),
                                        "m": np.eye(2), "t": (1, 2)})
    doc = decode_reply(raw, "align_result")
    assert doc == {"protocol": 1, "kind": "align_result", "fitness": 0.5, "nan": None, "m": [[1.0, 0.0], [0.0, 1.0]],
                   "t": [1, 2]}
    assert decode_error(encode_error("busy", "full", "r1")) == ("busy", "full", "r1")
    assert decode_error(b"Timeout") == ("internal", "Timeout", None)
    with pytest.raises(ProtocolError, match="expected a health reply"):
        decode_reply(raw, "health")
    with pytest.raises(ProtocolError, match="reply speaks protocol 9") as info:
        decode_reply(b'{"protocol": 9, "kind": "health"}')
    assert info.value.code == "unsupported_version"
    assert jsonable({"a": [np.int64(3), np.bool_(True), float("inf")]}) == {"a": [3, True, None]}


def test_encode_message_is_the_documented_layout() -> None:
    raw = encode_message({"kind": "scan"}, [Buffer("points", SRC[:1], "array", "<f4")])
    magic, version, flags, mlen = struct.unpack_from("<4sHHI", raw)
    assert (magic, version, flags) == (MAGIC, 1, 0)
    meta = json.loads(raw[12:12 + mlen])
    assert meta["buffers"][0]["offset"] == 0 and meta["buffers"][0]["nbytes"] == 12
    assert len(raw) == 12 + mlen + 12
    assert np.frombuffer(raw[12 + mlen:], "<f4").tolist() == SRC[0].astype(np.float32).tolist()


def _test_vector() -> bytes:
    text = PROTOCOL_MD.read_text(encoding="utf-8")
    block = text.split("<!-- test-vector:begin -->")[1].split("<!-- test-vector:end -->")[0]
    out = bytearray()
    for line in block.splitlines():
        if re.match(r"^[0-9a-f]{8}  ", line):
            assert int(line[:8], 16) == len(out), line
            out += bytes.fromhex(line[10:57])
    return bytes(out)


def test_protocol_md_test_vector_decodes_as_documented() -> None:
    raw = _test_vector()
    assert len(raw) == 212 and struct.unpack_from("<I", raw, 8)[0] == 176
    req = decode_request(raw)
    assert req.request_id == "r1" and req.deadline_ms == 500 and req.target_map == "corridor"
    assert req.target is None and req.init is None and req.config == RegistrationConfig()
    assert req.source.tolist() == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    assert raw == encode_message(json.loads(raw[12:12 + 176]) | {},
                                 [Buffer("source", [[1, 2, 3], [4, 5, 6]], "array", "<f4")])
