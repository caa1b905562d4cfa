"""Reading and writing rigid poses: 4x4 text matrices, KITTI pose files, 3DMatch/Redwood ``.log``
files and Stanford scanning repository ``.conf`` files.

Every pose is a 4x4 float64 matrix ``T_a_b`` that maps points of frame b into frame a:
``p_a = T_a_b[:3, :3] @ p_b + T_a_b[:3, 3]``. Every pose read or written is checked: finite,
last row ``[0 0 0 1]``, rotation orthonormal within ``tol`` (``max |R^T R - I|``; 1e-4 by
default, 1e-3 for 3DMatch ``.log`` files, see :data:`LOG_ORTHONORMAL_TOLERANCE`) with det +1.
Values are returned as read (not re-orthonormalised); writers use Python's shortest
round-trip float format, so a written pose reads back bit for bit.

Bad files raise :class:`InvalidInputError` naming the path, the line and what was wrong.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .checks import existing_file
from .errors import InvalidInputError

__all__ = [
    "LogEntry",
    "read_pose",
    "write_pose",
    "read_kitti_poses",
    "write_kitti_poses",
    "read_3dmatch_log",
    "write_3dmatch_log",
    "read_stanford_conf",
    "rigid_pose",
    "ORTHONORMAL_TOLERANCE",
    "LOG_ORTHONORMAL_TOLERANCE",
]

log = logging.getLogger(__name__)

ORTHONORMAL_TOLERANCE = 1e-4
"""Largest ``|R^T R - I|`` entry accepted for the rotation block of a pose (default ``tol``)."""

LOG_ORTHONORMAL_TOLERANCE = 1e-3
"""Default ``tol`` for 3DMatch ``.log`` files: the published 3DMatch ground truth is not
orthonormal to 1e-4 (7-scenes-redkitchen ``gt.log``: 279 of 506 matrices exceed 1e-4, the worst
5.1e-4, det(R) down to 0.9993), so the stricter default would refuse the benchmark's own files."""

_LAST_ROW_TOLERANCE = 1e-9


# ---------------------------------------------------------------------------------------------
# helpers


def _check_pose(t: NDArray[np.float64], where: str,
                tol: float = ORTHONORMAL_TOLERANCE) -> NDArray[np.float64]:
    """``t`` (4, 4) float64 if it is a rigid transform (rotation orthonormal within ``tol``), else
    InvalidInputError naming ``where``."""
    if not np.isfinite(t).all():
        bad = np.argwhere(~np.isfinite(t))[0]
        msg = (f"{where}: {int((~np.isfinite(t)).sum())} non-finite values "
               f"(first {t[bad[0], bad[1]]} at row {bad[0]}, column {bad[1]})")
        raise InvalidInputError(msg)
    if np.abs(t[3] - (0.0, 0.0, 0.0, 1.0)).max() > _LAST_ROW_TOLERANCE:
        msg = f"{where}: last row is [{' '.join(f'{v:g}' for v in t[3])}], expected [0 0 0 1]"
        raise InvalidInputError(msg)
    r = t[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > tol:
        msg = f"{where}: rotation is not orthonormal: max |R^T R - I| = {err:.3g} (tolerance {tol:g})"
        raise InvalidInputError(msg)
    det = float(np.linalg.det(r))
    if det < 0:
        msg = f"{where}: rotation has det {det:.6g}, expected +1 (the matrix is a reflection)"
        raise InvalidInputError(msg)
    return t


def _as_pose(value: ArrayLike, where: str, tol: float = ORTHONORMAL_TOLERANCE) -> NDArray[np.float64]:
    """A (4, 4) float64 copy of a (4, 4) or (3, 4) array, checked by :func:`_check_pose`."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer past float64
        msg = f"{where}: not a numeric matrix"
        raise InvalidInputError(msg) from None
    if arr.shape == (3, 4):
        arr = np.vstack([arr, (0.0, 0.0, 0.0, 1.0)])
    if arr.shape != (4, 4):
        msg = f"{where}: expected a 4x4 (or 3x4) matrix, got shape {arr.shape}"
        raise InvalidInputError(msg)
    return _check_pose(arr, where, tol)


def rigid_pose(value: ArrayLike, where: str = "pose", *,
               tol: float = LOG_ORTHONORMAL_TOLERANCE) -> NDArray[np.float64]:
    """A (4, 4) float64 rigid transform from ``value`` (4x4, or 3x4 without the last row): its
    last row ``[0 0 0 1]``, its rotation orthonormal within ``tol`` (1e-3 by default: poses
    written with 6 digits, and 3DMatch's ground truth, pass) and not a reflection, then replaced
    by the nearest rotation, so that what is composed with it stays rigid. Raises
    :class:`InvalidInputError` naming ``where`` and the numbers otherwise."""
    t = _as_pose(value, where, tol)
    u, _, vt = np.linalg.svd(t[:3, :3])
    t[:3, :3] = u @ vt
    return t


def _lines(path: str | Path) -> tuple[Path, list[str]]:
    p = existing_file(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        msg = f"{p}: cannot read ({exc.strerror})"
        raise InvalidInputError(msg) from None
    except UnicodeDecodeError as exc:
        msg = f"{p}: not a text file (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})"
        raise InvalidInputError(msg) from None
    return p, text.splitlines()


def _numbers(words: list[str], where: str, expected: int) -> list[float]:
    if len(words) != expected:
        msg = f"{where}: expected {expected} numbers, got {len(words)}"
        raise InvalidInputError(msg)
    return _floats(words, where)


def _floats(words: Sequence[str], where: str) -> list[float]:
    """``words`` as floats; the first that is not a number named in the error."""
    try:
        return [float(w) for w in words]
    except ValueError:
        bad = next(w for w in words if not _is_float(w))
        msg = f"{where}: not a number: {bad!r}"
        raise InvalidInputError(msg) from None


def _is_float(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _fmt(row: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in row)


def _write(path: str | Path, text: str) -> Path:
    p = Path(path)
    try:
        p.write_text(text, encoding="utf-8")
    except OSError as exc:
        msg = f"{p}: cannot write ({exc.strerror})"
        raise InvalidInputError(msg) from None
    return p


# ---------------------------------------------------------------------------------------------
# one 4x4 matrix


def read_pose(path: str | Path, *, tol: float = ORTHONORMAL_TOLERANCE) -> NDArray[np.float64]:
    """The (4, 4) float64 pose in a text file: 4 rows of 4 whitespace-separated numbers, or 3 rows
    (a 3x4 ``[R | t]``, to which the row ``[0 0 0 1]`` is added). Blank lines and ``#`` comments
    are ignored. The frames are whatever the file's author meant (e.g. ``T_target_source.txt``
    maps source points into the target frame)."""
    p, lines = _lines(path)
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines, start=1):
        words = line.split("#", 1)[0].split()
        if words:
            rows.append(_numbers(words, f"{p} line {lineno}", 4))
    if len(rows) not in (3, 4):
        msg = f"{p}: expected a 4x4 or 3x4 matrix, found {len(rows)} rows of 4 numbers"
        raise InvalidInputError(msg)
    return _as_pose(rows, str(p), tol)


def write_pose(path: str | Path, pose: ArrayLike, *, comment: str | None = None,
               tol: float = ORTHONORMAL_TOLERANCE) -> None:
    """Write a (4, 4) (or (3, 4)) pose as 4 text rows that :func:`read_pose` reads back exactly;
    ``comment`` (may span lines) is written first as ``#`` lines."""
    t = _as_pose(pose, f"{Path(path)}: pose", tol)
    head = "".join(f"# {c}\n" for c in comment.splitlines()) if comment else ""
    _write(path, head + "".join(_fmt(row) + "\n" for row in t))


# ---------------------------------------------------------------------------------------------
# KITTI


def read_kitti_poses(path: str | Path, *, tol: float = ORTHONORMAL_TOLERANCE) -> NDArray[np.float64]:
    """The (N, 4, 4) float64 poses of a KITTI odometry pose file.

    One pose per line, 12 numbers: the row-major 3x4 ``[R | t]`` of frame k (line k + 1). In the
    KITTI ground truth that is ``T_world_cam0k`` (left camera of frame k into the camera frame of
    frame 0), not the velodyne frame: LiDAR poses need the calibration ``Tr`` (velo -> cam0),
    ``T_velo_i_velo_j = inv(Tr) @ inv(P_i) @ P_j @ Tr``. Blank lines are allowed only at the end
    (one inside would shift every later frame index)."""
    p, lines = _lines(path)
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        msg = f"{p}: the file holds no poses"
        raise InvalidInputError(msg)
    out = np.empty((len(lines), 4, 4), dtype=np.float64)
    for k, line in enumerate(lines):
        where = f"{p} line {k + 1}"
        if not line.strip():
            msg = f"{where}: blank line inside the file (each line is one frame; a gap would shift them)"
            raise InvalidInputError(msg)
        out[k] = _as_pose(np.reshape(_numbers(line.split(), where, 12), (3, 4)), where, tol)
    log.debug("read %d KITTI poses from %s", len(out), p)
    return out


def write_kitti_poses(path: str | Path, poses: ArrayLike, *, tol: float = ORTHONORMAL_TOLERANCE) -> None:
    """Write (N, 4, 4) (or (N, 3, 4)) poses as a KITTI pose file: one line of the 12 row-major
    numbers of ``[R | t]`` per pose, read back exactly by :func:`read_kitti_poses`."""
    p = Path(path)
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] not in ((4, 4), (3, 4)) or arr.shape[0] == 0:
        msg = f"{p}: poses must have shape (N, 4, 4) or (N, 3, 4) with N >= 1, got {arr.shape}"
        raise InvalidInputError(msg)
    checked = [_as_pose(t, f"{p}: poses[{k}]", tol) for k, t in enumerate(arr)]
    _write(p, "".join(_fmt(t[:3].ravel()) + "\n" for t in checked))


# ---------------------------------------------------------------------------------------------
# 3DMatch / Redwood .log


@dataclass(frozen=True, eq=False)
class LogEntry:
    """One entry of a 3DMatch/Redwood ``.log`` file.

    ``transformation`` is the (4, 4) float64 ``T_i_j``: it maps points of fragment ``j`` into
    the frame of fragment ``i`` (``p_i = T @ p_j``). ``n`` is the third number of the metadata
    line (in 3DMatch ``gt.log``, the number of fragments of the scene). The matrix is stored as
    a read-only copy; entries compare equal when i, j, n and every matrix entry are equal."""

    i: int
    j: int
    n: int
    transformation: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("i", "j", "n"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                msg = f"LogEntry.{name} must be an integer, got {value!r}"
                raise InvalidInputError(msg)
            object.__setattr__(self, name, int(value))
        t = np.array(self.transformation, dtype=np.float64)
        if t.shape != (4, 4):
            msg = f"LogEntry({self.i}, {self.j}, {self.n}): transformation must be 4x4, got shape {t.shape}"
            raise InvalidInputError(msg)
        t.setflags(write=False)
        object.__setattr__(self, "transformation", t)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LogEntry):
            return NotImplemented
        return ((self.i, self.j, self.n) == (other.i, other.j, other.n)
                and np.array_equal(self.transformation, other.transformation))

    __hash__ = None  # type: ignore[assignment]  # holds an array: unhashable, like a list


def read_3dmatch_log(path: str | Path, *, tol: float = LOG_ORTHONORMAL_TOLERANCE) -> list[LogEntry]:
    """The entries of a 3DMatch / Redwood ``.log`` file, in file order.

    Each entry is a metadata line ``i j n`` (three integers) followed by 4 lines of the 4x4
    matrix. Convention (3DMatch ground truth, checked on 7-scenes-redkitchen: entry ``0 4``
    aligns ``cloud_bin_4`` onto ``cloud_bin_0``): the matrix of entry (i, j) maps points of
    fragment j into the frame of fragment i, ``p_i = T @ p_j``; i.e. it is ``T_i_j``, the pose
    of fragment j in fragment i. Blank lines are ignored.

    The matrices are returned as written. Their rotations are checked with the looser
    ``tol`` = :data:`LOG_ORTHONORMAL_TOLERANCE` (1e-3) by default, because 3DMatch's own ground
    truth is only orthonormal to about 5e-4; project onto SO(3) before composing many of them."""
    p, lines = _lines(path)
    entries: list[LogEntry] = []
    head: tuple[int, int, int, int] | None = None  # i, j, n and the metadata line number
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines, start=1):
        words = line.split()
        if not words:
            continue
        where = f"{p} line {lineno}"
        if head is None:
            if len(words) != 3 or not all(_is_int(w) for w in words):
                msg = f"{where}: expected an entry header of 3 integers 'i j n', got {line.strip()!r}"
                raise InvalidInputError(msg)
            head = (int(words[0]), int(words[1]), int(words[2]), lineno)
            rows = []
            continue
        rows.append(_numbers(words, where, 4))
        if len(rows) == 4:
            i, j, n, at = head
            t = _as_pose(rows, f"{p} line {at + 1} (matrix of entry '{i} {j} {n}')", tol)
            entries.append(LogEntry(i, j, n, t))
            head = None
    if head is not None:
        i, j, n, at = head
        msg = f"{p}: entry '{i} {j} {n}' at line {at} has {len(rows)} of 4 matrix rows (the file ends)"
        raise InvalidInputError(msg)
    if not entries:
        msg = f"{p}: the file holds no entries"
        raise InvalidInputError(msg)
    log.debug("read %d .log entries from %s", len(entries), p)
    return entries


def _is_int(word: str) -> bool:
    try:
        int(word)
    except ValueError:
        return False
    return True


def write_3dmatch_log(path: str | Path, entries: Iterable[LogEntry], *,
                      tol: float = LOG_ORTHONORMAL_TOLERANCE) -> None:
    """Write entries as a 3DMatch / Redwood ``.log`` file (``i j n`` then 4 matrix rows each),
    read back exactly by :func:`read_3dmatch_log`; same convention (matrix = ``T_i_j``)."""
    p = Path(path)
    parts: list[str] = []
    for k, e in enumerate(entries):
        if not isinstance(e, LogEntry):
            msg = f"{p}: entries[{k}] is a {type(e).__name__}, expected a LogEntry"
            raise InvalidInputError(msg)
        t = _as_pose(e.transformation, f"{p}: entries[{k}] ('{e.i} {e.j} {e.n}')", tol)
        parts.append(f"{e.i}\t{e.j}\t{e.n}\n" + "".join(_fmt(row) + "\n" for row in t))
    if not parts:
        msg = f"{p}: no entries to write"
        raise InvalidInputError(msg)
    _write(p, "".join(parts))


# ---------------------------------------------------------------------------------------------
# Stanford .conf


def _quaternion_matrix(w: float, x: float, y: float, z: float) -> NDArray[np.float64]:
    """The rotation of the unit quaternion w + xi + yj + zk (Hamilton convention)."""
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_stanford_conf(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """The scan poses of a Stanford 3D Scanning Repository ``.conf`` file (e.g. ``bun.conf``):
    ``{scan file name: (4, 4) T_world_scan}``, in file order.

    Lines are ``bmesh <file> tx ty tz qi qj qk qr`` (``camera ...`` lines, a viewer setting, are
    skipped; blank lines and ``#`` comments too). Convention, verified on the bunny scans (it is
    the one of the 8 sign/order/inverse variants under which the scans overlap, and it gives
    ``derived_gt_T_bun000_from_bun045.txt`` to 4e-7):

        p_world = R(q)^T @ p_scan + t,   q = qr + qi i + qj j + qk k  (scalar part written last)

    i.e. the quaternion as written is the inverse (conjugate) rotation, world -> scan, while the
    translation is applied after rotating: ``T_world_scan = [[R(q)^T, t], [0, 1]]``. The
    quaternion is normalised first (the files give 6 digits, so ``R`` is exactly orthonormal).
    The relative pose mapping scan b into scan a is ``inv(T[a]) @ T[b]``; in ``bun.conf``
    ``bun000.ply`` is the identity, so ``T["bun045.ply"]`` itself maps bun045 into bun000."""
    p, lines = _lines(path)
    poses: dict[str, NDArray[np.float64]] = {}
    for lineno, line in enumerate(lines, start=1):
        words = line.split("#", 1)[0].split()
        if not words or words[0] == "camera":
            continue
        where = f"{p} line {lineno}"
        if words[0] != "bmesh":
            msg = f"{where}: expected 'bmesh <file> tx ty tz qi qj qk qr' or 'camera ...', got {words[0]!r}"
            raise InvalidInputError(msg)
        if len(words) < 2:
            msg = f"{where}: 'bmesh' without a file name"
            raise InvalidInputError(msg)
        name = words[1]
        tx, ty, tz, qi, qj, qk, qr = _numbers(words[2:], f"{where} ('bmesh {name}')", 7)
        q = np.array([qr, qi, qj, qk])
        norm = float(np.linalg.norm(q))
        if not np.isfinite(q).all() or abs(norm - 1.0) > 1e-3:
            msg = (f"{where}: quaternion (qi qj qk qr) = ({qi:g} {qj:g} {qk:g} {qr:g}) "
                   f"has norm {norm:g}, expected 1")
            raise InvalidInputError(msg)
        if name in poses:
            msg = f"{where}: {name} appears twice"
            raise InvalidInputError(msg)
        t = np.eye(4)
        t[:3, :3] = _quaternion_matrix(*(q / norm)).T
        t[:3, 3] = (tx, ty, tz)
        poses[name] = _check_pose(t, where)
    if not poses:
        msg = f"{p}: the file holds no 'bmesh' lines"
        raise InvalidInputError(msg)
    log.debug("read %d scan poses from %s", len(poses), p)
    return poses
