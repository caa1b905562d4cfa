"""The wire format of the scanreg service, version 1 (the reference is ``service/PROTOCOL.md``).

A request is one binary message::

    offset  size  field
    0       4     magic b"SREG"
    4       2     version, uint16 little-endian (1)
    6       2     flags, uint16 little-endian (0; anything else is refused)
    8       4     metadata length J, uint32 little-endian
    12      J     metadata: a UTF-8 JSON object
    12 + J  ...   data section: the bytes of the buffers the metadata describes

Buffers are raw little-endian arrays (``"encoding": "array"``, dtype ``"<f4"`` or ``"<f8"``,
shape ``[N, 3]``; ``[N]`` for per-point ``times``) or ROS 2 ``sensor_msgs/msg/PointCloud2``
messages in CDR with their 4-byte encapsulation header (``"encoding": "pointcloud2"``), as
rmw_zenoh sends them. Their byte ``offset`` counts from the start of the data section.
Replies are UTF-8 JSON objects (``"kind"`` says which), error replies too (with ``"code"``).

Decoders check every size against :class:`Limits` before allocating and raise
:class:`~service.errors.ProtocolError` (``code`` ``bad_request``, ``unsupported_version`` or
``too_large``) with the numbers involved; nothing raises ``struct.error``, ``KeyError`` or
``json.JSONDecodeError``. A payload refused on its size alone still names its request when its
header and metadata are sound (:func:`peek_request_id`). Points come back as (N, 3) float64 in
the scan's own frame; ``transformation`` and ``init`` are 4x4 ``T_target_source``.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeGuard

import numpy as np
from numpy.typing import NDArray

from registration.errors import InvalidInputError
from registration.pipeline import RegistrationConfig
from registration.poses import rigid_pose

from .errors import ProtocolError

__all__ = [
    "DTYPES",
    "HEADER_SIZE",
    "MAGIC",
    "MAP_ID_PATTERN",
    "PEEK_METADATA_BYTES",
    "PROTOCOL_VERSION",
    "AlignRequest",
    "Buffer",
    "Limits",
    "MapPutRequest",
    "ScanMessage",
    "check_map_id",
    "decode_error",
    "decode_reply",
    "decode_request",
    "decode_scan",
    "encode_align_request",
    "encode_error",
    "encode_map_put",
    "encode_message",
    "encode_reply",
    "encode_scan",
    "jsonable",
    "peek_request_id",
    "split_message",
]

FloatArray = NDArray[np.float64]

MAGIC = b"SREG"
PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = (1,)
_HEADER = struct.Struct("<4sHHI")
HEADER_SIZE = _HEADER.size  # 12

DTYPES: dict[str, np.dtype[Any]] = {"<f4": np.dtype("<f4"), "<f8": np.dtype("<f8")}
"""Array dtypes a buffer may have (numpy's spelling: little-endian float32 and float64)."""

ENCODINGS = ("array", "pointcloud2")

MAP_ID_PATTERN = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
"""A map id: 1-64 of ``A-Z a-z 0-9 _ . -`` (one zenoh key chunk, no wildcards)."""

PEEK_METADATA_BYTES = 64 * 2**10
"""At most this much metadata is read to find the ``request_id`` of a request refused before it
is decoded (:func:`peek_request_id`): a real request's metadata is well under 2 KiB."""

_REQUEST_ID_MAX = 128
_CONFIG_MAX_DEPTH = 4

# The fields each kind of message may have in its metadata; the buffers it may carry
# (name: (required, trailing shape)); the zenoh key family it is sent on.
_FIELDS: dict[str, frozenset[str]] = {
    "align": frozenset({"kind", "request_id", "deadline_ms", "init", "config", "target_map", "buffers"}),
    "put_map": frozenset({"kind", "request_id", "map_id", "config", "buffers"}),
    "scan": frozenset({"kind", "stamp_ns", "frame_id", "buffers"}),
}
_BUFFERS: dict[str, dict[str, tuple[bool, tuple[int, ...]]]] = {
    "align": {"source": (True, (3,)), "target": (False, (3,))},
    "put_map": {"points": (True, (3,))},
    "scan": {"points": (True, (3,)), "times": (False, ())},
}
_BUFFER_FIELDS = {
    "array": frozenset({"name", "encoding", "dtype", "shape", "offset", "nbytes"}),
    "pointcloud2": frozenset({"name", "encoding", "offset", "nbytes"}),
}


@dataclass(frozen=True)
class Limits:
    """What a decoder accepts: the whole payload, its JSON metadata, points per scan (a
    PointCloud2's ``height x width`` counts before its NaN points are dropped) and per map."""

    max_payload_bytes: int = 64 * 2**20
    max_metadata_bytes: int = 2**20
    max_points: int = 1_000_000
    max_map_points: int = 4_000_000


@dataclass(frozen=True, eq=False)
class AlignRequest:
    """A decoded ``align`` request: ``source`` (N, 3) float64 in the source frame; ``target``
    (M, 3) in the target frame or None when ``target_map`` names a cached map; ``init`` a 4x4
    guess of ``T_target_source`` or None; ``config`` the request's validated overrides (with
    ``config_overrides`` as sent); ``deadline_ms`` relative to the service's receipt."""

    source: FloatArray
    target: FloatArray | None
    target_map: str | None
    init: FloatArray | None
    config: RegistrationConfig
    config_overrides: dict[str, Any]
    deadline_ms: float | None
    request_id: str | None
    source_encoding: str = "array"
    target_encoding: str | None = "array"


@dataclass(frozen=True, eq=False)
class MapPutRequest:
    """A decoded ``put_map`` request: the map's (M, 3) float64 ``points`` in the map frame and
    the configuration its preprocessing uses (``config.voxel_size`` None: chosen from the map)."""

    map_id: str | None
    points: FloatArray
    config: RegistrationConfig
    config_overrides: dict[str, Any]
    request_id: str | None


@dataclass(frozen=True, eq=False)
class ScanMessage:
    """One scan of a stream (odometry input): (N, 3) float64 ``points`` in ``frame_id``, stamp
    in integer nanoseconds, per-point ``times`` (N,) (unit as sent) or None."""

    points: FloatArray
    stamp_ns: int
    frame_id: str
    times: FloatArray | None = None


@dataclass(frozen=True)
class Buffer:
    """One buffer to encode: ``data`` is an (N, 3) or (N,) array (sent as ``dtype``) or the raw
    CDR bytes of a PointCloud2 (``encoding="pointcloud2"``)."""

    name: str
    data: Any
    encoding: Literal["array", "pointcloud2"] = "array"
    dtype: str = "<f8"


@dataclass(frozen=True)
class _Descriptor:
    name: str
    encoding: str
    offset: int
    nbytes: int
    dtype: str | None = None
    shape: tuple[int, ...] = field(default_factory=tuple)


def _fail(message: str, code: str = "bad_request", request_id: str | None = None) -> ProtocolError:
    return ProtocolError(message, code=code, request_id=request_id)


# ---------------------------------------------------------------------------------------------
# encoding


def encode_message(metadata: Mapping[str, Any], buffers: Sequence[Buffer] = ()) -> bytes:
    """The bytes of one message: header, ``metadata`` (a JSON object; its ``buffers`` list is
    filled in here) and the buffers back to back in the data section. No value is checked
    beyond what encoding needs (tests use this to build malformed messages)."""
    descriptors: list[dict[str, Any]] = []
    chunks: list[bytes | memoryview] = []
    offset = 0
    for buf in buffers:
        raw: bytes | memoryview
        if buf.encoding == "pointcloud2":
            raw = bytes(buf.data)
            desc: dict[str, Any] = {"name": buf.name, "encoding": "pointcloud2"}
        else:
            if buf.dtype not in DTYPES:
                msg = f"buffer {buf.name!r}: dtype {buf.dtype!r} is not one of {sorted(DTYPES)}"
                raise _fail(msg)
            arr = np.ascontiguousarray(buf.data, dtype=DTYPES[buf.dtype])
            # its bytes, joined below without a copy of their own
            raw = memoryview(arr.reshape(-1).view(np.uint8))  # type: ignore[arg-type]
            desc = {"name": buf.name, "encoding": "array", "dtype": buf.dtype, "shape": list(arr.shape)}
        desc["offset"] = offset
        desc["nbytes"] = len(raw)
        descriptors.append(desc)
        chunks.append(raw)
        offset += len(raw)
    meta = dict(metadata)
    meta["buffers"] = descriptors
    try:
        text = json.dumps(meta, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as exc:  # a NaN or an object among the metadata
        raise _fail(f"the request's metadata is not JSON: {exc}") from None
    return b"".join([_HEADER.pack(MAGIC, PROTOCOL_VERSION, 0, len(text)), text, *chunks])


def _points_buffer(name: str, data: Any, dtype: str) -> Buffer:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return Buffer(name, bytes(data), "pointcloud2")
    arr = np.asarray(data)
    if arr.ndim != 2 or arr.shape[1] != 3:
        msg = f"{name} must have shape (N, 3), got {arr.shape}"
        raise _fail(msg)
    return Buffer(name, arr, "array", dtype)


def _pose_list(t: Any, what: str) -> list[list[float]]:
    try:
        arr = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # ragged rows, words, integers past float64
        raise _fail(f"{what} must be a 4x4 matrix of numbers, got {_short(t)}") from None
    if arr.shape != (4, 4):
        msg = f"{what} must be a 4x4 matrix, got shape {arr.shape}"
        raise _fail(msg)
    rigid_pose(arr, what)  # what the service would refuse (NaN, not rigid), refused before sending
    return [[float(v) for v in row] for row in arr]


def _config_overrides(config: RegistrationConfig | Mapping[str, Any] | None) -> dict[str, Any]:
    if config is None:
        return {}
    if isinstance(config, RegistrationConfig):
        return dict(config.model_dump(mode="json", by_alias=True, exclude_defaults=True))
    if not isinstance(config, Mapping):
        msg = f"config must be a RegistrationConfig or a mapping of its fields, got {type(config).__name__}"
        raise InvalidInputError(msg)
    try:
        RegistrationConfig(**config)  # the service would refuse what this refuses (NaN, unknown fields, ...)
    except TypeError as exc:  # keys that are not strings
        raise InvalidInputError(f"config: {exc}") from None
    return dict(config)


def encode_align_request(source: Any, target: Any = None, *, target_map: str | None = None, init: Any = None,
                         config: RegistrationConfig | Mapping[str, Any] | None = None,
                         deadline_ms: float | None = None, request_id: str | None = None,
                         dtype: str = "<f8") -> bytes:
    """An ``align`` request: ``source`` (N, 3) and ``target`` (M, 3) arrays (sent as ``dtype``)
    or PointCloud2 CDR bytes; or ``target_map`` instead of ``target``; ``init`` a 4x4 guess of
    ``T_target_source``; ``config`` a :class:`RegistrationConfig` (its non-default values are
    sent) or a dict of overrides; ``deadline_ms`` how long the caller will wait."""
    if (target is None) == (target_map is None):
        msg = "give exactly one of target and target_map"
        raise _fail(msg)
    meta: dict[str, Any] = {"kind": "align"}
    if request_id is not None:
        meta["request_id"] = request_id
    if deadline_ms is not None:
        meta["deadline_ms"] = float(deadline_ms)
    if init is not None:
        meta["init"] = _pose_list(init, "init")
    overrides = _config_overrides(config)
    if overrides:
        meta["config"] = overrides
    buffers = [_points_buffer("source", source, dtype)]
    if target_map is not None:
        meta["target_map"] = target_map
    else:
        buffers.append(_points_buffer("target", target, dtype))
    return encode_message(meta, buffers)


def encode_map_put(points: Any, *, map_id: str | None = None,
                   config: RegistrationConfig | Mapping[str, Any] | None = None,
                   request_id: str | None = None, dtype: str = "<f8") -> bytes:
    """A ``put_map`` request: the map's (M, 3) ``points`` (or PointCloud2 CDR bytes) and the
    configuration of its preprocessing (``voxel_size`` among it)."""
    meta: dict[str, Any] = {"kind": "put_map"}
    if map_id is not None:
        meta["map_id"] = map_id
    if request_id is not None:
        meta["request_id"] = request_id
    overrides = _config_overrides(config)
    if overrides:
        meta["config"] = overrides
    return encode_message(meta, [_points_buffer("points", points, dtype)])


def encode_scan(points: Any, *, stamp_ns: int = 0, frame_id: str = "", times: Any = None,
                dtype: str = "<f4") -> bytes:
    """A ``scan`` message (odometry input in this format rather than PointCloud2 CDR)."""
    buffers = [_points_buffer("points", points, dtype)]
    if times is not None:
        buffers.append(Buffer("times", np.asarray(times).reshape(-1), "array", "<f8"))
    return encode_message({"kind": "scan", "stamp_ns": int(stamp_ns), "frame_id": frame_id}, buffers)


# ---------------------------------------------------------------------------------------------
# decoding


def split_message(payload: bytes | bytearray | memoryview, limits: Limits = Limits()
                  ) -> tuple[dict[str, Any], memoryview]:
    """The JSON metadata (a dict) and the data section of a message, after checking the header
    and the sizes. Raises :class:`ProtocolError`."""
    buf = memoryview(payload).cast("B")
    n = len(buf)
    if n > limits.max_payload_bytes:
        msg = f"payload of {n} bytes exceeds the limit of {limits.max_payload_bytes} bytes"
        raise _fail(msg, "too_large", peek_request_id(lambda k: buf[:k], n, limits))
    if n < HEADER_SIZE:
        msg = f"message truncated: {n} bytes, the header alone needs {HEADER_SIZE}"
        raise _fail(msg)
    mlen = _metadata_length(buf[:HEADER_SIZE], n, limits)
    return _metadata(buf[HEADER_SIZE:HEADER_SIZE + mlen]), buf[HEADER_SIZE + mlen:]


def _metadata_length(head: bytes | bytearray | memoryview, n: int, limits: Limits) -> int:
    """The metadata length that the ``HEADER_SIZE`` bytes ``head`` of an ``n``-byte payload
    announce, once magic, version, flags and the length itself are checked; raises
    :class:`ProtocolError`."""
    magic, version, flags, mlen = _HEADER.unpack(head)
    if magic != MAGIC:
        msg = f"not a scanreg message: magic {bytes(magic)!r}, expected {MAGIC!r}"
        raise _fail(msg)
    if version not in SUPPORTED_VERSIONS:
        msg = (f"protocol version {version} is not supported; this service speaks version(s) "
               f"{', '.join(map(str, SUPPORTED_VERSIONS))}")
        raise _fail(msg, "unsupported_version")
    if flags != 0:
        msg = f"header flags are 0x{flags:04x}; version 1 defines none (must be 0)"
        raise _fail(msg)
    if mlen > limits.max_metadata_bytes:
        msg = f"metadata of {mlen} bytes exceeds the limit of {limits.max_metadata_bytes} bytes"
        raise _fail(msg, "too_large")
    if HEADER_SIZE + mlen > n:
        msg = (f"message truncated: the header announces {mlen} bytes of metadata, but only "
               f"{n - HEADER_SIZE} bytes follow it")
        raise _fail(msg)
    return int(mlen)


def _metadata(raw: bytes | bytearray | memoryview) -> dict[str, Any]:
    """The metadata section ``raw`` as a JSON object; raises :class:`ProtocolError`."""
    try:
        meta = json.loads(bytes(raw).decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError as exc:
        msg = f"metadata is not UTF-8 (byte {exc.start} of {len(raw)})"
        raise _fail(msg) from None
    except (ValueError, RecursionError) as exc:
        msg = f"metadata is not valid JSON ({exc})"
        raise _fail(msg) from None
    if not isinstance(meta, dict):
        msg = f"metadata must be a JSON object, got {type(meta).__name__}"
        raise _fail(msg)
    return meta


def peek_request_id(read: Callable[[int], bytes | bytearray | memoryview | None], size: int,
                    limits: Limits = Limits()) -> str | None:
    """The ``request_id`` of a request that is refused before it is decoded (a payload over the
    size limit, a service that is stopping), read from its header and metadata alone.

    ``read(k)`` gives the first ``k`` bytes of the ``size``-byte payload (or None when it cannot);
    it is asked twice at most: for the header, then for the header and the metadata, and never
    for the data section. None, never an exception, when the header is not a sound version-1
    header (magic, version, flags 0), when its metadata length is past
    ``limits.max_metadata_bytes``, :data:`PEEK_METADATA_BYTES` or the payload's end, or when the
    metadata is not a JSON object with a valid ``request_id`` (a string of at most 128 characters)."""
    if size < HEADER_SIZE:
        return None
    head = read(HEADER_SIZE)
    if head is None or len(head) != HEADER_SIZE:
        return None
    try:  # the checks split_message makes, without raising
        mlen = _metadata_length(head, size, limits)
        if mlen > PEEK_METADATA_BYTES:
            return None
        whole = read(HEADER_SIZE + mlen)
        if whole is None or len(whole) != HEADER_SIZE + mlen:
            return None
        return _request_id(_metadata(memoryview(whole)[HEADER_SIZE:]))
    except ProtocolError:
        return None


def _no_constant(name: str) -> Any:
    msg = f"{name} is not valid JSON"
    raise ValueError(msg)


def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    """A JSON number that is a float too: JSON integers have no bound, and 10**400 made float()
    raise OverflowError (an internal error, its request_id lost) where a bad request was due."""
    if isinstance(v, bool):
        return False
    return isinstance(v, float) or (isinstance(v, int) and -_FLOAT_MAX <= v <= _FLOAT_MAX)


_FLOAT_MAX = int(np.finfo(np.float64).max)


def _request_id(meta: dict[str, Any]) -> str | None:
    rid = meta.get("request_id")
    if rid is None:
        return None
    if not isinstance(rid, str) or len(rid) > _REQUEST_ID_MAX:
        what = f"a string of {len(rid)} characters" if isinstance(rid, str) else type(rid).__name__
        msg = f"request_id must be a string of at most {_REQUEST_ID_MAX} characters, got {what}"
        raise _fail(msg)
    return rid


def _check_fields(meta: dict[str, Any], kind: str, rid: str | None) -> None:
    unknown = sorted(set(meta) - _FIELDS[kind])
    if unknown:
        msg = (f"unknown field{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in {kind} "
               f"metadata (known: {', '.join(sorted(_FIELDS[kind]))})")
        raise _fail(msg, request_id=rid)


def _descriptors(meta: dict[str, Any], kind: str, data_len: int, rid: str | None) -> dict[str, _Descriptor]:
    raw = meta.get("buffers")
    if not isinstance(raw, list):
        msg = f"metadata field 'buffers' must be a list, got {type(raw).__name__ if raw is not None else 'nothing'}"
        raise _fail(msg, request_id=rid)
    allowed = _BUFFERS[kind]
    out: dict[str, _Descriptor] = {}
    for k, d in enumerate(raw):
        where = f"buffers[{k}]"
        if not isinstance(d, dict):
            raise _fail(f"{where} must be an object, got {type(d).__name__}", request_id=rid)
        name, enc = d.get("name"), d.get("encoding")
        if not isinstance(name, str) or not isinstance(enc, str):
            msg = f"{where}: name and encoding must be strings, got {type(name).__name__} and {type(enc).__name__}"
            raise _fail(msg, request_id=rid)
        if name not in allowed:
            msg = f"{where}: name {name!r} is not a {kind} buffer (known: {', '.join(allowed)})"
            raise _fail(msg, request_id=rid)
        if name in out:
            raise _fail(f"{where}: buffer {name!r} appears twice", request_id=rid)
        if enc not in ENCODINGS:
            msg = f"{where} ({name}): encoding {enc!r} is not one of {', '.join(ENCODINGS)}"
            raise _fail(msg, request_id=rid)
        if name == "times" and enc != "array":
            raise _fail(f"{where} (times): must be an array", request_id=rid)
        unknown = sorted(set(d) - _BUFFER_FIELDS[enc])
        if unknown:
            msg = (f"{where} ({name}): unknown field{'s' if len(unknown) > 1 else ''} "
                   f"{', '.join(map(repr, unknown))} (known for {enc}: {', '.join(sorted(_BUFFER_FIELDS[enc]))})")
            raise _fail(msg, request_id=rid)
        off, nb = d.get("offset"), d.get("nbytes")
        if not (_is_int(off) and off >= 0 and _is_int(nb) and nb >= 0):
            msg = f"{where} ({name}): offset and nbytes must be non-negative integers, got {off!r} and {nb!r}"
            raise _fail(msg, request_id=rid)
        if off + nb > data_len:
            msg = (f"{where} ({name}): bytes {off}..{off + nb} lie beyond the data section of {data_len} "
                   f"bytes: the message is truncated")
            raise _fail(msg, request_id=rid)
        dtype, shape = None, ()
        if enc == "array":
            dtype = d.get("dtype")
            if not isinstance(dtype, str) or dtype not in DTYPES:
                msg = f"{where} ({name}): dtype {dtype!r} is not one of {', '.join(sorted(DTYPES))}"
                raise _fail(msg, request_id=rid)
            sh = d.get("shape")
            trailing = allowed[name][1]
            if (not isinstance(sh, list) or len(sh) != 1 + len(trailing) or not all(_is_int(v) and v >= 0 for v in sh)
                    or tuple(sh[1:]) != trailing):
                want = "[N, 3]" if trailing else "[N]"
                msg = f"{where} ({name}): shape must be {want} with N >= 0, got {sh!r}"
                raise _fail(msg, request_id=rid)
            shape = tuple(sh)
        out[name] = _Descriptor(name, enc, off, nb, dtype, shape)
    for name, (required, _) in allowed.items():
        if required and name not in out:
            raise _fail(f"{kind} request has no {name!r} buffer", request_id=rid)
    spans = sorted((d.offset, d.offset + d.nbytes, d.name) for d in out.values())
    for (a0, a1, an), (b0, _, bn) in itertools.pairwise(spans):
        if b0 < a1:
            msg = f"buffers {an!r} (bytes {a0}..{a1}) and {bn!r} (from byte {b0}) overlap"
            raise _fail(msg, request_id=rid)
    end = max((s[1] for s in spans), default=0)
    if end != data_len:
        msg = f"the data section holds {data_len} bytes, but the buffers end at byte {end}"
        raise _fail(msg, request_id=rid)
    return out


def _cdr_point_count(data: memoryview) -> int:
    """``height * width`` of a PointCloud2 CDR message, read from its header before any decoding
    (so that the point limit is checked before anything is allocated)."""
    n = len(data)
    if n < 4:
        raise InvalidInputError(f"CDR message of {n} bytes is shorter than its 4-byte encapsulation header")
    kind = int.from_bytes(data[:2], "big")
    if kind not in (0, 1):
        raise InvalidInputError(f"CDR encapsulation 0x{kind:04x} is not plain CDR (0x0000 or 0x0001)")
    order = "<" if kind == 1 else ">"
    pos = 4

    def u32(what: str) -> int:
        nonlocal pos
        pos += (-(pos - 4)) % 4
        if pos + 4 > n:
            raise InvalidInputError(f"CDR PointCloud2 message ends at byte {n} inside {what} (byte {pos})")
        (v,) = struct.unpack_from(order + "I", data, pos)
        pos += 4
        return int(v)

    u32("header.stamp.sec")
    u32("header.stamp.nanosec")
    length = u32("the length of header.frame_id")  # (not "pos += u32(...)": u32 moves pos)
    pos += length
    height = u32("height")
    width = u32("width")
    return height * width


def _decode_buffer(desc: _Descriptor, data: memoryview, max_points: int, rid: str | None,
                   return_times: bool = False) -> tuple[FloatArray, ScanMessage | None]:
    from registration.data.rosbag import decode_pointcloud2_cdr

    view = data[desc.offset:desc.offset + desc.nbytes]
    if desc.encoding == "pointcloud2":
        try:
            count = _cdr_point_count(view)
            if count > max_points:
                msg = f"{desc.name}: PointCloud2 of {count} points exceeds the limit of {max_points} points"
                raise _fail(msg, "too_large", rid)
            cloud = decode_pointcloud2_cdr(view, return_times=return_times)
        except ProtocolError:
            raise
        except InvalidInputError as exc:
            raise _fail(f"{desc.name}: bad PointCloud2 CDR: {exc}", request_id=rid) from None
        if cloud.points.shape[0] == 0:
            msg = f"{desc.name}: PointCloud2 has no finite points ({count} points, all NaN or none)"
            raise _fail(msg, request_id=rid)
        return cloud.points, ScanMessage(cloud.points, cloud.stamp_ns, cloud.frame_id, cloud.times)
    assert desc.dtype is not None
    dt = DTYPES[desc.dtype]
    n = desc.shape[0]
    limit = max_points
    if n > limit:
        msg = f"{desc.name}: {n} points exceed the limit of {limit} points"
        raise _fail(msg, "too_large", rid)
    width = int(np.prod(desc.shape[1:], dtype=np.int64)) if len(desc.shape) > 1 else 1
    need = n * width * dt.itemsize
    if desc.nbytes != need:
        msg = (f"{desc.name}: nbytes is {desc.nbytes}, but shape {list(desc.shape)} of {desc.dtype} needs "
               f"{need} bytes")
        raise _fail(msg, request_id=rid)
    if n == 0:
        raise _fail(f"{desc.name} is empty (0 points)", request_id=rid)
    arr = np.frombuffer(view, dtype=dt, count=n * width).astype(np.float64).reshape(desc.shape)
    if np.isfinite(arr).all():  # the usual case, tested on the whole array (0.1 ms, not 3 per row)
        return arr, None
    bad = ~np.isfinite(arr) if arr.ndim == 1 else ~np.isfinite(arr).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        msg = f"{desc.name}: {int(bad.sum())} of {n} rows hold NaN or inf (first at row {first})"
        raise _fail(msg, request_id=rid)
    return arr, None


def _pose(value: Any, what: str, rid: str | None) -> FloatArray:
    ok = (isinstance(value, list) and len(value) == 4
          and all(isinstance(r, list) and len(r) == 4 and all(_is_number(v) for v in r) for r in value))
    if not ok:
        raise _fail(f"{what} must be a 4x4 list of numbers (row-major), got {_short(value)}", request_id=rid)
    try:
        return rigid_pose(value, what)  # finite, last row [0 0 0 1], orthonormal to 1e-3, no reflection
    except InvalidInputError as exc:
        raise _fail(str(exc), request_id=rid) from None


def _short(value: Any) -> str:
    try:
        text = json.dumps(value) if not isinstance(value, str) else repr(value)
    except (TypeError, ValueError):  # not JSON (numpy rows, objects): as Python shows it
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _depth(value: Any, level: int = 0) -> int:
    """How deep ``value`` nests (iteratively: a 400-deep config must not exhaust the stack)."""
    deepest, stack = level, [(value, level)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
            deepest = max(deepest, d + 1)
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)
            deepest = max(deepest, d + 1)
    return deepest


def _config(meta: dict[str, Any], rid: str | None) -> tuple[RegistrationConfig, dict[str, Any]]:
    raw = meta.get("config", {})
    if not isinstance(raw, dict):
        raise _fail(f"config must be a JSON object, got {type(raw).__name__}", request_id=rid)
    if _depth(raw) > _CONFIG_MAX_DEPTH:
        raise _fail(f"config nests deeper than {_CONFIG_MAX_DEPTH} levels", request_id=rid)
    try:
        return RegistrationConfig(**raw), raw
    except InvalidInputError as exc:
        raise _fail(f"config: {exc}", request_id=rid) from None
    except TypeError as exc:  # keys that are not strings cannot come from JSON; other oddities
        raise _fail(f"config: {exc}", request_id=rid) from None


def check_map_id(map_id: Any, rid: str | None = None) -> str:
    """``map_id`` if it is a valid map id (:data:`MAP_ID_PATTERN`), else :class:`ProtocolError`."""
    if not isinstance(map_id, str) or MAP_ID_PATTERN.fullmatch(map_id) is None:
        msg = f"map id {_short(map_id)} is not 1-64 characters of A-Z a-z 0-9 _ . -"
        raise _fail(msg, request_id=rid)
    return map_id


def decode_request(payload: bytes | bytearray | memoryview, limits: Limits = Limits(), *,
                   expect: str | None = None) -> AlignRequest | MapPutRequest:
    """Decode an ``align`` or ``put_map`` request (``expect`` names the kind the key calls for).

    Checks, in order and before allocating anything large: the payload size, the header
    (magic, version, flags, metadata length), the JSON metadata (known fields and types), the
    buffer table (names, encodings, offsets inside the data section, no overlap, no trailing
    bytes), each buffer's declared size against the limits, then decodes the buffers and
    refuses NaN/inf and empty scans. Raises :class:`ProtocolError`."""
    meta, data = split_message(payload, limits)
    rid = _request_id(meta)
    kind = meta.get("kind")
    if kind not in ("align", "put_map"):
        msg = f"kind {_short(kind)} is not a request this service takes (align, put_map)"
        raise _fail(msg, request_id=rid)
    if expect is not None and kind != expect:
        raise _fail(f"a {kind} message was sent where a {expect} request is expected", request_id=rid)
    _check_fields(meta, kind, rid)
    descs = _descriptors(meta, kind, len(data), rid)
    config, overrides = _config(meta, rid)
    if kind == "put_map":
        map_id = meta.get("map_id")
        if map_id is not None:
            check_map_id(map_id, rid)
        points, _ = _decode_buffer(descs["points"], data, limits.max_map_points, rid)
        return MapPutRequest(map_id, points, config, overrides, rid)
    deadline = meta.get("deadline_ms")
    if deadline is not None and not (_is_number(deadline) and math.isfinite(deadline) and deadline > 0):
        raise _fail(f"deadline_ms must be a positive number of milliseconds, got {_short(deadline)}", request_id=rid)
    init = _pose(meta["init"], "init", rid) if meta.get("init") is not None else None
    target_map = meta.get("target_map")
    if target_map is not None:
        check_map_id(target_map, rid)
    if (target_map is None) == ("target" not in descs):
        msg = ("an align request needs a target: either a 'target' buffer or 'target_map', not both"
               if target_map is not None else "an align request needs a 'target' buffer or a 'target_map'")
        raise _fail(msg, request_id=rid)
    source, _ = _decode_buffer(descs["source"], data, limits.max_points, rid)
    target = None
    if "target" in descs:
        target, _ = _decode_buffer(descs["target"], data, limits.max_points, rid)
    return AlignRequest(source, target, target_map, init, config, overrides,
                        float(deadline) if deadline is not None else None, rid,
                        descs["source"].encoding, descs["target"].encoding if "target" in descs else None)


def decode_scan(payload: bytes | bytearray | memoryview, limits: Limits = Limits()) -> ScanMessage:
    """A scan of a stream: a ``scan`` message of this protocol (starts with :data:`MAGIC`) or
    the raw CDR of a ROS 2 PointCloud2 (as rmw_zenoh publishes it). Raises :class:`ProtocolError`."""
    buf = memoryview(payload).cast("B")
    if len(buf) > limits.max_payload_bytes:
        msg = f"payload of {len(buf)} bytes exceeds the limit of {limits.max_payload_bytes} bytes"
        raise _fail(msg, "too_large")
    if bytes(buf[:4]) != MAGIC:
        desc = _Descriptor("scan", "pointcloud2", 0, len(buf))
        _, scan = _decode_buffer(desc, buf, limits.max_points, None, return_times=True)
        assert scan is not None
        return scan
    meta, data = split_message(buf, limits)
    if meta.get("kind") != "scan":
        raise _fail(f"kind {_short(meta.get('kind'))} is not a scan")
    _check_fields(meta, "scan", None)
    descs = _descriptors(meta, "scan", len(data), None)
    stamp, frame = meta.get("stamp_ns", 0), meta.get("frame_id", "")
    if not _is_int(stamp) or stamp < 0:
        raise _fail(f"stamp_ns must be a non-negative integer, got {_short(stamp)}")
    if not isinstance(frame, str):
        raise _fail(f"frame_id must be a string, got {_short(frame)}")
    points, cloud = _decode_buffer(descs["points"], data, limits.max_points, None, return_times=True)
    times = cloud.times if cloud is not None else None
    if "times" in descs:
        times, _ = _decode_buffer(descs["times"], data, limits.max_points, None)
        if times.shape[0] != points.shape[0]:
            raise _fail(f"times has {times.shape[0]} values for {points.shape[0]} points")
    return ScanMessage(points, int(cloud.stamp_ns if cloud is not None and not stamp else stamp),
                       cloud.frame_id if cloud is not None and not frame else frame, times)


# ---------------------------------------------------------------------------------------------
# replies


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays made plain, tuples made lists and non-finite
    floats made None (JSON has no NaN), recursively."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def encode_reply(kind: str, body: Mapping[str, Any]) -> bytes:
    """A reply: the UTF-8 JSON object ``{"protocol": 1, "kind": kind, **body}``."""
    doc = {"protocol": PROTOCOL_VERSION, "kind": kind, **jsonable(dict(body))}
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_reply(payload: bytes | bytearray | memoryview, kind: str | None = None) -> dict[str, Any]:
    """The JSON object of a reply (``kind`` checked when given). Raises :class:`ProtocolError`."""
    try:
        doc = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise _fail(f"reply is not UTF-8 JSON ({type(exc).__name__}: {exc}): {bytes(payload)[:60]!r}") from None
    if not isinstance(doc, dict):
        raise _fail(f"reply must be a JSON object, got {type(doc).__name__}")
    if doc.get("protocol") not in SUPPORTED_VERSIONS:
        raise _fail(f"reply speaks protocol {doc.get('protocol')!r}, this client {PROTOCOL_VERSION}",
                    "unsupported_version")
    if kind is not None and doc.get("kind") != kind:
        raise _fail(f"expected a {kind} reply, got kind {doc.get('kind')!r}")
    return doc


def encode_error(code: str, message: str, request_id: str | None = None) -> bytes:
    """An error reply: ``{"protocol": 1, "kind": "error", "code", "message", "request_id"}``."""
    return encode_reply("error", {"code": code, "message": message, "request_id": request_id})


def decode_error(payload: bytes | bytearray | memoryview) -> tuple[str, str, str | None]:
    """(code, message, request_id) of an error reply. Anything else (zenoh's own ``Timeout``,
    a foreign queryable's text) is code ``internal`` with its text as the message."""
    raw = bytes(payload)
    try:
        doc = json.loads(raw.decode("utf-8"))
        if isinstance(doc, dict) and doc.get("kind") == "error" and isinstance(doc.get("code"), str):
            rid = doc.get("request_id")
            return doc["code"], str(doc.get("message", "")), rid if isinstance(rid, str) else None
    except (UnicodeDecodeError, ValueError, RecursionError):
        pass
    return "internal", raw[:200].decode("utf-8", "replace"), None
