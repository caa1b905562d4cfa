"""Dataset loaders: registration pairs and scan sequences with ground truth, read from a
dataset's own folder layout.

Two kinds of result:

- a :class:`~registration.pairs.Pair` (``source``, ``target``, ``T_target_source`` mapping
  source points into the target frame, and the dataset's success tolerances), for datasets of
  pairs: :func:`threedmatch_pairs`, :func:`threedlomatch_pairs`, :func:`stanford_pairs`,
  :func:`load_pair`;
- a :class:`Scan` (``index``, ``timestamp``, ``points``, ``T_world_scan``, ``name``) for
  sequences: :func:`kitti_sequence`, :func:`eth_sequence`, :func:`folder_sequence` return a
  lazy :class:`ScanSequence` (files are read when a scan is indexed), and
  :func:`~registration.data.rosbag.rosbag_scans` an iterator. :func:`pairs_from_sequence`
  turns a sequence with poses into pairs (consecutive, chosen, or at a baseline distance
  :func:`pairs_at_distance`).

Frames: ``T_world_scan`` maps scan points into the sequence's world frame
(``p_world = T @ p_scan``); a pair of scans s (source) and t (target) has
``T_target_source = inv(T_world_t) @ T_world_s``. Index pairs are written ``(source, target)``.

:data:`LOADERS` maps dataset names to these functions (an explicit dict, no discovery), and
:func:`shared_pairs` builds the project's shared real pairs (:data:`registration.pairs.SHARED_PAIRS`)
through them. Every error (missing folder or file, a bad pose file, counts that disagree) raises
:class:`~registration.errors.InvalidInputError` naming the path and the numbers.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidInputError
from ..io import POINT_SUFFIXES, read_points
from ..pairs import SHARED_PAIRS, Pair
from ..poses import (
    ORTHONORMAL_TOLERANCE,
    _as_pose,
    _floats,
    _is_float,
    _lines,
    read_3dmatch_log,
    read_kitti_poses,
    read_pose,
    read_stanford_conf,
)
from .rosbag import rosbag_scans

__all__ = [
    "Scan",
    "ScanSequence",
    "pairs_from_sequence",
    "pairs_at_distance",
    "KITTI_00_TR_VELO_CAM0",
    "read_kitti_calib",
    "read_kitti_times",
    "kitti_lidar_poses",
    "kitti_sequence",
    "read_3dmatch_overlaps",
    "threedmatch_pairs",
    "threedlomatch_pairs",
    "stanford_pairs",
    "read_eth_points",
    "read_eth_poses",
    "eth_sequence",
    "read_tum_poses",
    "folder_sequence",
    "load_pair",
    "rosbag_scans",
    "LOADERS",
    "shared_pairs",
]

log = logging.getLogger(__name__)

Missing = Literal["error", "skip"]


# ---------------------------------------------------------------------------------------------
# scans and sequences


@dataclass(frozen=True, eq=False)
class Scan:
    """One scan of a sequence.

    ``index``: the scan's number in its dataset (KITTI frame number, ETH scan number, position in
    a folder or bag). ``timestamp``: seconds, None when the dataset has no times. ``points``:
    (N, 3) float64 in the scan's own (sensor) frame. ``T_world_scan``: (4, 4) pose mapping scan
    points into the sequence's world frame, or None when unknown. ``name``: the file stem or
    message id. ``point_times``: (N,) per-point times when the source has them (ROS clouds with
    a time field, on request), else None."""

    index: int
    timestamp: float | None
    points: NDArray[np.float64]
    T_world_scan: NDArray[np.float64] | None
    name: str
    point_times: NDArray[np.float64] | None = None


def _natural_key(path: Path) -> tuple[Any, ...]:
    """Sort key: digit runs compare as numbers (``scan_2`` before ``scan_10``)."""
    return tuple((0, int(part), part) if part.isdigit() else (1, 0, part)
                 for part in re.split(r"(\d+)", path.name) if part)


@dataclass(frozen=True, eq=False)
class ScanSequence(Sequence[Scan]):
    """A lazy sequence of scans: ``seq[k]`` reads file ``paths[k]`` and returns its :class:`Scan`.

    ``indices[k]`` is the dataset's number of scan k (KITTI frame), ``timestamps`` (K,) seconds
    or None, ``poses`` (K, 4, 4) ``T_world_scan`` or None, ``reader`` reads a path into (N, 3)
    float64 points. ``rot_tol_deg`` / ``trans_tol`` are the dataset's success tolerances, passed
    on to the pairs of :func:`pairs_from_sequence`. Slicing gives a sub-sequence that keeps the
    dataset's indices."""

    name: str
    paths: tuple[Path, ...]
    indices: tuple[int, ...]
    timestamps: NDArray[np.float64] | None
    poses: NDArray[np.float64] | None
    rot_tol_deg: float
    trans_tol: float
    reader: Callable[[Path], NDArray[np.float64]] = read_points

    def __post_init__(self) -> None:
        k = len(self.paths)
        if len(self.indices) != k:
            msg = f"sequence {self.name}: {k} paths but {len(self.indices)} indices"
            raise InvalidInputError(msg)
        if len(set(self.indices)) != k:
            msg = f"sequence {self.name}: scan indices repeat ({k} scans, {len(set(self.indices))} distinct)"
            raise InvalidInputError(msg)
        if self.timestamps is not None and np.shape(self.timestamps) != (k,):
            msg = f"sequence {self.name}: {k} scans but timestamps of shape {np.shape(self.timestamps)}"
            raise InvalidInputError(msg)
        if self.poses is not None and np.shape(self.poses) != (k, 4, 4):
            msg = f"sequence {self.name}: {k} scans but poses of shape {np.shape(self.poses)}"
            raise InvalidInputError(msg)

    def __len__(self) -> int:
        return len(self.paths)

    @overload
    def __getitem__(self, item: int) -> Scan: ...

    @overload
    def __getitem__(self, item: slice) -> ScanSequence: ...

    def __getitem__(self, item: int | slice) -> Scan | ScanSequence:
        if isinstance(item, slice):
            return dataclasses.replace(
                self, paths=self.paths[item], indices=self.indices[item],
                timestamps=None if self.timestamps is None else self.timestamps[item],
                poses=None if self.poses is None else self.poses[item])
        k = range(len(self.paths))[item]  # IndexError for out of range, as a sequence should
        return Scan(
            index=self.indices[k],
            timestamp=None if self.timestamps is None else float(self.timestamps[k]),
            points=self.reader(self.paths[k]),
            T_world_scan=None if self.poses is None else self.poses[k].copy(),
            name=self.paths[k].stem,
        )

    def position(self, index: int) -> int:
        """The position in this sequence of the scan whose dataset index is ``index``."""
        try:
            return self.indices.index(index)
        except ValueError:
            shown = f"{self.indices[0]}..{self.indices[-1]}" if self.indices else "none"
            msg = f"sequence {self.name} has no scan {index} ({len(self)} scans, indices {shown})"
            raise InvalidInputError(msg) from None


def _relative(poses: NDArray[np.float64], s: int, t: int) -> NDArray[np.float64]:
    """``T_target_source = inv(T_world_t) @ T_world_s`` for positions s and t."""
    return np.asarray(np.linalg.solve(poses[t], poses[s]), dtype=np.float64)


def pairs_from_sequence(seq: ScanSequence, index_pairs: Iterable[tuple[int, int]] | None = None, *,
                        rot_tol_deg: float | None = None, trans_tol: float | None = None,
                        prefix: str | None = None) -> Iterator[Pair]:
    """Registration pairs between scans of a sequence with poses, read lazily.

    ``index_pairs``: ``(source, target)`` dataset indices (``Scan.index``, e.g. KITTI frame
    numbers); None means consecutive scans, each scan onto the one before it. Each pair has
    ``T_target_source = inv(T_world_target) @ T_world_source`` and is named
    ``"{prefix}_{source}_{target}"`` (``prefix`` defaults to the sequence name). Tolerances
    default to the sequence's. The last two scans read are kept, so a chain reads each file once.
    """
    if seq.poses is None:
        msg = f"sequence {seq.name} has no poses: pairs need ground truth"
        raise InvalidInputError(msg)
    if index_pairs is None:
        chosen = [(seq.indices[k + 1], seq.indices[k]) for k in range(len(seq) - 1)]
    else:
        chosen = [(int(s), int(t)) for s, t in index_pairs]
    positions = [(seq.position(s), seq.position(t)) for s, t in chosen]  # unknown indices raise here
    rot = seq.rot_tol_deg if rot_tol_deg is None else float(rot_tol_deg)
    trans = seq.trans_tol if trans_tol is None else float(trans_tol)
    return _sequence_pairs(seq, chosen, positions, rot, trans, prefix or seq.name)


def _sequence_pairs(seq: ScanSequence, chosen: list[tuple[int, int]], positions: list[tuple[int, int]],
                    rot: float, trans: float, prefix: str) -> Iterator[Pair]:
    assert seq.poses is not None
    cache = _PairCache(seq.reader)
    for (s, t), (ps, pt) in zip(chosen, positions, strict=True):
        src, tgt = cache.pair(seq.paths[ps], seq.paths[pt])
        yield Pair(f"{prefix}_{s}_{t}", src, tgt, _relative(seq.poses, ps, pt), rot, trans)


class _PairCache:
    """Reads the two scans of a pair, keeping those of the previous pair that are needed again
    (a chain of pairs reads each file once)."""

    def __init__(self, reader: Callable[[Path], NDArray[np.float64]]) -> None:
        self.reader = reader
        self.held: dict[Path, NDArray[np.float64]] = {}

    def pair(self, source: Path, target: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        self.held = {p: v for p, v in self.held.items() if p in (source, target)}
        for p in (source, target):
            if p not in self.held:
                self.held[p] = self.reader(p)
        return self.held[source], self.held[target]


def pairs_at_distance(seq: ScanSequence, distance: float, tolerance: float) -> list[tuple[int, int]]:
    """``(source, target)`` index pairs whose scan origins are ``distance`` +- ``tolerance`` apart
    (in the poses' units), chained along the sequence: starting at the first scan as target, the
    source is the first later scan in that band; that source is the next target, and so on (a
    target with no scan in the band is skipped). With ``distance=10`` this is the usual "KITTI
    10 m" selection, measured between LiDAR origins; FCGF's published list differs slightly (it
    measures camera centres and takes the frame before the first one beyond 10 m)."""
    if seq.poses is None:
        msg = f"sequence {seq.name} has no poses: pairs at a distance need them"
        raise InvalidInputError(msg)
    if not (math.isfinite(distance) and distance > 0 and math.isfinite(tolerance) and tolerance >= 0):
        msg = f"distance must be positive and tolerance non-negative, got {distance} and {tolerance}"
        raise InvalidInputError(msg)
    origins = seq.poses[:, :3, 3]
    out: list[tuple[int, int]] = []
    t = 0
    while t < len(seq) - 1:
        d = np.linalg.norm(origins[t + 1:] - origins[t], axis=1)
        hits = np.flatnonzero(np.abs(d - distance) <= tolerance)
        if hits.size == 0:
            t += 1
            continue
        s = t + 1 + int(hits[0])
        out.append((seq.indices[s], seq.indices[t]))
        t = s
    log.debug("%s: %d pairs at %g +- %g", seq.name, len(out), distance, tolerance)
    return out


# ---------------------------------------------------------------------------------------------
# small file helpers


def _existing_dir(path: str | Path, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        msg = f"{p}: no such folder ({what})"
        raise InvalidInputError(msg)
    if not p.is_dir():
        msg = f"{p}: not a folder ({what})"
        raise InvalidInputError(msg)
    return p


def _tolerances(rot_tol_deg: float, trans_tol: float) -> tuple[float, float]:
    for name, v in (("rot_tol_deg", rot_tol_deg), ("trans_tol", trans_tol)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            msg = f"{name} must be a positive number, got {v!r}"
            raise InvalidInputError(msg)
    return float(rot_tol_deg), float(trans_tol)


def _check_missing(missing: str) -> None:
    if missing not in ("error", "skip"):
        msg = f"missing must be 'error' or 'skip', got {missing!r}"
        raise InvalidInputError(msg)


def _pose_from(value: str | Path | ArrayLike, what: str) -> NDArray[np.float64]:
    """A (4, 4) pose from a text file (:func:`read_pose`), a ``.npy`` file or an array."""
    if isinstance(value, (str, Path)):
        p = Path(value)
        if p.suffix.lower() != ".npy":
            return read_pose(p)
        if not p.is_file():
            msg = f"{p}: no such file ({what})"
            raise InvalidInputError(msg)
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            msg = f"{p}: not a readable .npy array ({exc})"
            raise InvalidInputError(msg) from None
        return _as_pose(arr, str(p))
    return _as_pose(value, what)


# ---------------------------------------------------------------------------------------------
# KITTI odometry / SemanticKITTI

KITTI_00_TR_VELO_CAM0 = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0],
])
"""``Tr`` of KITTI odometry sequence 00 (``calib.txt``): velodyne -> left grey camera cam0,
``p_cam0 = Tr @ p_velo``, i.e. ``T_cam0_velo``. For folders without a ``calib.txt``."""
KITTI_00_TR_VELO_CAM0.setflags(write=False)


def read_kitti_calib(path: str | Path) -> NDArray[np.float64]:
    """``Tr`` (4, 4) = ``T_cam0_velo`` from a KITTI odometry ``calib.txt`` (the line ``Tr: `` and
    12 numbers, row-major 3x4; ``Tr_velo_to_cam:`` of the raw data is read too)."""
    p = Path(path)
    for lineno, line in enumerate(_lines(p)[1], start=1):
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            where = f"{p} line {lineno}"
            words = rest.split()
            if len(words) != 12:
                msg = f"{where}: {key.strip()} has {len(words)} numbers, expected 12 (a 3x4 matrix)"
                raise InvalidInputError(msg)
            return _as_pose(np.reshape(_floats(words, where), (3, 4)), where)
    msg = f"{p}: no 'Tr:' line (the velodyne -> camera calibration)"
    raise InvalidInputError(msg)


def read_kitti_times(path: str | Path) -> NDArray[np.float64]:
    """The (K,) float64 timestamps (seconds) of a KITTI ``times.txt``, one per frame."""
    p = Path(path)
    lines = _lines(p)[1]
    while lines and not lines[-1].strip():
        lines.pop()
    out = np.empty(len(lines))
    for k, line in enumerate(lines):
        words = line.split()
        if len(words) != 1:
            msg = f"{p} line {k + 1}: expected 1 number (seconds), got {len(words)}"
            raise InvalidInputError(msg)
        out[k] = _floats(words, f"{p} line {k + 1}")[0]
        if not math.isfinite(out[k]):
            msg = f"{p} line {k + 1}: time {words[0]!r} is not a finite number of seconds"
            raise InvalidInputError(msg)
    if not lines:
        msg = f"{p}: the file holds no times"
        raise InvalidInputError(msg)
    return out


def kitti_lidar_poses(camera_poses: ArrayLike, Tr: ArrayLike) -> NDArray[np.float64]:
    """LiDAR poses (K, 4, 4) ``T_world_velo = inv(Tr) @ P @ Tr`` from KITTI camera poses ``P``
    (K, 4, 4) ``T_cam0(0)_cam0(k)`` and ``Tr`` = ``T_cam0_velo``; the world is the velodyne
    frame of frame 0 (when ``P[0]`` is the identity). The relative pose mapping frame j into frame
    i is then ``inv(Tr) @ inv(P_i) @ P_j @ Tr``."""
    P = np.asarray(camera_poses, dtype=np.float64)
    tr = np.asarray(Tr, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or tr.shape != (4, 4):
        msg = f"camera poses must be (K, 4, 4) and Tr (4, 4), got {P.shape} and {tr.shape}"
        raise InvalidInputError(msg)
    return np.asarray(np.linalg.inv(tr) @ P @ tr, dtype=np.float64)


def _kitti_layout(root: Path, seq: str) -> tuple[Path, Path, list[Path]]:
    """(sequence folder, scan folder, pose file candidates) of the three accepted layouts."""
    upstream = root / "sequences" / seq
    if (upstream / "velodyne").is_dir():
        return upstream, upstream / "velodyne", [upstream / "poses.txt", root / "poses" / f"{seq}.txt"]
    if (root / "velodyne").is_dir():
        official = root.parent.parent / "poses" / f"{root.name}.txt"
        return root, root / "velodyne", [root / "poses.txt", official]
    if any(root.glob("*.bin")):
        return root, root, [root / "poses.txt"]
    msg = (f"{root}: not a KITTI odometry folder: found neither sequences/{seq}/velodyne/, "
           f"velodyne/ nor *.bin scans")
    raise InvalidInputError(msg)


def kitti_sequence(root: str | Path, sequence: str | int = "00", *, poses: str | Path | None = None,
                   calib: str | Path | ArrayLike | None = None, times: str | Path | None = None,
                   rot_tol_deg: float = 5.0, trans_tol: float = 0.6, name: str | None = None) -> ScanSequence:
    """A KITTI odometry sequence with LiDAR poses ``T_world_scan`` (the velodyne frame of the
    sequence's first frame), read lazily.

    Layouts of ``root``: the KITTI/SemanticKITTI dataset root (``sequences/<seq>/velodyne/*.bin``,
    ``sequences/<seq>/calib.txt``, ``times.txt``, ``poses/<seq>.txt`` or SemanticKITTI's
    ``sequences/<seq>/poses.txt``); a sequence folder (``velodyne/``, ``calib.txt``, ...); or a
    flat folder of ``NNNNNN.bin`` files. A scan's file name is its frame number, so a subset of
    the frames may be present.

    ``poses``: a KITTI pose file (camera poses ``T_cam0(0)_cam0(k)``, one line per frame; both
    the official ``poses/<seq>.txt`` and SemanticKITTI's ``poses.txt`` use this frame); None
    finds ``poses.txt`` (SemanticKITTI, preferred: its poses agree with the scans to about 1 cm
    where the official GPS/INS poses are off by up to 0.7 m at the start of sequence 00) and
    then ``poses/<seq>.txt``; without either the scans have no pose. ``calib``: a ``calib.txt``
    path or the 4x4 ``Tr`` itself (e.g. :data:`KITTI_00_TR_VELO_CAM0`); None reads the
    sequence's ``calib.txt``. LiDAR poses are ``inv(Tr) @ P @ Tr``. ``times``: a ``times.txt``
    (None: the sequence's own if present).

    Default tolerances 5 deg / 0.6 m, as the project's KITTI pairs. Raises
    :class:`InvalidInputError` when a scan's frame has no pose or time line (e.g. 10 scans, 9
    poses), for an unreadable pose or calibration file, and for scan names that are not frame
    numbers."""
    root_p = _existing_dir(root, "KITTI odometry")
    seq = f"{sequence:02d}" if isinstance(sequence, int) else str(sequence)
    seq_dir, scan_dir, candidates = _kitti_layout(root_p, seq)
    rot, trans = _tolerances(rot_tol_deg, trans_tol)
    files = list(scan_dir.glob("*.bin"))
    frames: list[int] = []
    for f in files:
        if not f.stem.isdigit():
            msg = f"{f}: a KITTI scan's name must be its frame number (e.g. 000042.bin)"
            raise InvalidInputError(msg)
        frames.append(int(f.stem))
    if not files:
        msg = f"{scan_dir}: no .bin scans"
        raise InvalidInputError(msg)
    order = np.argsort(frames, kind="stable")
    frames = [frames[k] for k in order]
    files = [files[k] for k in order]
    if len(set(frames)) != len(frames):
        msg = f"{scan_dir}: two scan files have the same frame number"
        raise InvalidInputError(msg)

    pose_file = Path(poses) if poses is not None else next((c for c in candidates if c.is_file()), None)
    lidar: NDArray[np.float64] | None = None
    if pose_file is not None:
        camera = read_kitti_poses(pose_file)
        _check_frames(frames, len(camera), pose_file, "poses", scan_dir)
        if calib is None:
            calib = seq_dir / "calib.txt"
            if not calib.is_file():
                msg = (f"{calib}: no such file; the LiDAR poses need the velodyne -> camera calibration "
                       f"Tr (pass calib= a calib.txt or the 4x4 matrix)")
                raise InvalidInputError(msg)
        tr = read_kitti_calib(calib) if isinstance(calib, (str, Path)) else _as_pose(calib, "calib (Tr)")
        lidar = kitti_lidar_poses(camera[frames], tr)
        log.debug("%s: %d scans, poses from %s", scan_dir, len(files), pose_file)
    else:
        log.info("%s: no pose file (looked for %s): scans without poses", scan_dir,
                 ", ".join(str(c) for c in candidates))
    times_file = Path(times) if times is not None else (seq_dir / "times.txt")
    stamps: NDArray[np.float64] | None = None
    if times is not None or times_file.is_file():
        all_times = read_kitti_times(times_file)
        _check_frames(frames, len(all_times), times_file, "times", scan_dir)
        stamps = all_times[frames]
    return ScanSequence(name or f"kitti{seq}", tuple(files), tuple(frames), stamps, lidar, rot, trans)


def _check_frames(frames: list[int], available: int, path: Path, what: str, scan_dir: Path) -> None:
    missing = [f for f in frames if f >= available]
    if missing:
        msg = (f"{path}: {available} {what} (frames 0-{available - 1}), but {scan_dir} has {len(frames)} "
               f"scans up to frame {frames[-1]}; {len(missing)} scans have no {what[:-1]} line")
        raise InvalidInputError(msg)
    if available != len(frames):
        log.info("%s: %d %s for %d scans in %s (a subset of the frames)", path, available, what,
                 len(frames), scan_dir)


# ---------------------------------------------------------------------------------------------
# 3DMatch / 3DLoMatch


def read_3dmatch_overlaps(path: str | Path) -> dict[tuple[int, int], float]:
    """``{(i, j): overlap}`` from a 3DMatch/3DLoMatch ``gt_overlap.log`` (lines ``i,j,overlap``;
    whitespace-separated is read too); overlap is the fraction in [0, 1]."""
    p = Path(path)
    out: dict[tuple[int, int], float] = {}
    for lineno, line in enumerate(_lines(p)[1], start=1):
        words = line.replace(",", " ").split()
        if not words:
            continue
        where = f"{p} line {lineno}"
        if len(words) != 3:
            msg = f"{where}: expected 'i,j,overlap', got {line.strip()!r}"
            raise InvalidInputError(msg)
        i, j, v = _floats(words, where)
        if not (math.isfinite(i) and math.isfinite(j)) or i != int(i) or j != int(j):
            msg = f"{where}: fragment numbers must be integers, got {words[0]} and {words[1]}"
            raise InvalidInputError(msg)
        if not 0.0 <= v <= 1.0:
            msg = f"{where}: overlap {words[2]} is not a fraction in [0, 1]"
            raise InvalidInputError(msg)
        out[(int(i), int(j))] = v
    return out


def _find_gt_dir(scene: Path) -> Path:
    for cand in (scene, scene.with_name(scene.name + "-evaluation")):
        if (cand / "gt.log").is_file():
            return cand
    msg = (f"{scene}: no gt.log in the scene folder or in {scene.name}-evaluation/ beside it "
           f"(pass gt_dir= the folder of the benchmark's gt.log)")
    raise InvalidInputError(msg)


def threedmatch_pairs(scene_dir: str | Path, gt_dir: str | Path | None = None, *,
                      fragment: str = "cloud_bin_{}.ply", select: Iterable[tuple[int, int]] | None = None,
                      min_overlap: float | None = None, max_overlap: float | None = None,
                      missing: Missing = "error", rot_tol_deg: float = 15.0, trans_tol: float = 0.3,
                      prefix: str | None = None) -> Iterator[Pair]:
    """The ground-truth pairs of a 3DMatch scene, read lazily in ``gt.log`` order.

    ``scene_dir`` holds the fragments (``fragment.format(k)``, default ``cloud_bin_<k>.ply``);
    ``gt_dir`` the benchmark files ``gt.log`` (and optionally ``gt_overlap.log``, ``gt.info``):
    by default the scene folder itself or the official ``<scene>-evaluation/`` beside it.

    Convention (3DMatch ``.log``, verified on 7-scenes-redkitchen against the shared
    ``derived_gt_T_0_from_4.txt``): entry ``i j n`` with matrix T maps fragment j into fragment
    i's frame, so the pair is source = fragment j, target = fragment i, ``T_target_source = T``,
    named ``"{prefix}_{j}_{i}"`` (prefix: the scene folder's name).

    ``select``: ``(source, target)`` fragment pairs to keep (each must be in gt.log);
    ``min_overlap`` / ``max_overlap``: keep entries whose ``gt_overlap.log`` overlap is in range
    (needs that file). ``missing``: a fragment file absent from ``scene_dir`` raises
    (``"error"``) or drops its pairs (``"skip"``). Default tolerances 15 deg / 0.3 m (the
    benchmark's success criteria). Checks run at the call; files are read while iterating."""
    _check_missing(missing)
    scene = _existing_dir(scene_dir, "3DMatch scene fragments")
    gt = _existing_dir(gt_dir, "3DMatch benchmark files") if gt_dir is not None else _find_gt_dir(scene)
    rot, trans = _tolerances(rot_tol_deg, trans_tol)
    entries = read_3dmatch_log(gt / "gt.log")
    if select is not None:
        wanted = [(int(s), int(t)) for s, t in select]
        have = {(e.j, e.i): e for e in entries}
        absent = [w for w in wanted if w not in have]
        if absent:
            msg = (f"{gt / 'gt.log'}: no entry for (source, target) {absent[0]} "
                   f"({len(absent)} of {len(wanted)} selected pairs absent; entries are 'target source n')")
            raise InvalidInputError(msg)
        entries = [have[w] for w in wanted]
    if min_overlap is not None or max_overlap is not None:
        overlaps = read_3dmatch_overlaps(gt / "gt_overlap.log")
        lo = -math.inf if min_overlap is None else float(min_overlap)
        hi = math.inf if max_overlap is None else float(max_overlap)
        unknown = [e for e in entries if (e.i, e.j) not in overlaps]
        if unknown:
            msg = (f"{gt / 'gt_overlap.log'}: no overlap for entry {unknown[0].i} {unknown[0].j} "
                   f"({len(unknown)} of {len(entries)} entries)")
            raise InvalidInputError(msg)
        entries = [e for e in entries if lo <= overlaps[(e.i, e.j)] <= hi]
    path_of = {k: scene / fragment.format(k) for e in entries for k in (e.i, e.j)}
    absent_files = sorted(k for k, p in path_of.items() if not p.is_file())
    if absent_files:
        if missing == "error":
            msg = (f"{path_of[absent_files[0]]}: no such fragment ({len(absent_files)} of {len(path_of)} "
                   f"fragments named in {gt / 'gt.log'} are absent; missing='skip' drops their pairs)")
            raise InvalidInputError(msg)
        before = len(entries)
        entries = [e for e in entries if e.i not in absent_files and e.j not in absent_files]
        log.info("%s: %d of %d pairs dropped, %d fragments absent", scene, before - len(entries), before,
                 len(absent_files))
    name = prefix or scene.name
    return _log_pairs(entries, path_of, name, rot, trans)


def _log_pairs(entries: list[Any], path_of: dict[int, Path], name: str, rot: float,
               trans: float) -> Iterator[Pair]:
    cache = _PairCache(read_points)
    for e in entries:
        src, tgt = cache.pair(path_of[e.j], path_of[e.i])
        yield Pair(f"{name}_{e.j}_{e.i}", src, tgt, np.array(e.transformation), rot, trans)


def threedlomatch_pairs(scene_dir: str | Path, gt_dir: str | Path, *, fragment: str = "cloud_bin_{}.ply",
                        select: Iterable[tuple[int, int]] | None = None, min_overlap: float | None = None,
                        max_overlap: float | None = None, missing: Missing = "error",
                        rot_tol_deg: float = 15.0, trans_tol: float = 0.3,
                        prefix: str | None = None) -> Iterator[Pair]:
    """3DLoMatch (Huang et al. 2021, the 10-30 % overlap pairs of the 3DMatch test scenes): the
    3DMatch fragments of ``scene_dir`` with the low-overlap benchmark's ``gt.log`` in ``gt_dir``
    (e.g. ``benchmarks/3DLoMatch/<scene>/``). Same convention, options and tolerances as
    :func:`threedmatch_pairs`; pairs are named ``"3dlomatch_{scene}_{j}_{i}"`` by default."""
    scene = Path(scene_dir)
    return threedmatch_pairs(scene, gt_dir, fragment=fragment, select=select, min_overlap=min_overlap,
                             max_overlap=max_overlap, missing=missing, rot_tol_deg=rot_tol_deg,
                             trans_tol=trans_tol, prefix=prefix or f"3dlomatch_{scene.name}")


# ---------------------------------------------------------------------------------------------
# Stanford 3D Scanning Repository


def stanford_pairs(folder: str | Path, conf: str | Path | None = None, *, reference: str | None = None,
                   select: Iterable[str] | None = None, missing: Missing = "error",
                   rot_tol_deg: float = 5.0, trans_tol: float = 0.01,
                   prefix: str | None = None) -> Iterator[Pair]:
    """Each scan of a Stanford scanning-repository folder registered onto a reference scan.

    ``conf``: the ``.conf`` file of scan poses (default: the folder's only ``*.conf``), read by
    :func:`~registration.poses.read_stanford_conf` (``T_world_scan`` per scan, the convention
    verified on the bunny). ``reference``: the target scan's file name (default: the first
    ``bmesh`` line). Pairs follow the file's order: source = each other scan, target = the
    reference, ``T_target_source = inv(T_world_ref) @ T_world_scan``, named
    ``"{prefix}_{source stem}_{reference stem}"`` (prefix: the conf file's stem). ``select``:
    source file names to keep. ``missing``: a scan listed in the conf but absent raises
    (``"error"``) or is left out (``"skip"``; the reference must exist). Default tolerances
    5 deg / 0.01 (metres, the bunny's units)."""
    _check_missing(missing)
    root = _existing_dir(folder, "Stanford scans")
    rot, trans = _tolerances(rot_tol_deg, trans_tol)
    if conf is None:
        confs = sorted(root.glob("*.conf"))
        if len(confs) != 1:
            listed = ", ".join(c.name for c in confs) or "none"
            msg = f"{root}: {len(confs)} .conf files ({listed}); pass conf="
            raise InvalidInputError(msg)
        conf_path = confs[0]
    else:
        conf_path = Path(conf)
    poses = read_stanford_conf(conf_path)
    ref = reference or next(iter(poses))
    if ref not in poses:
        msg = f"{conf_path}: no scan {ref!r} (scans: {', '.join(poses)})"
        raise InvalidInputError(msg)
    sources = [n for n in poses if n != ref]
    if select is not None:
        wanted = list(select)
        unknown = [n for n in wanted if n not in poses or n == ref]
        if unknown:
            msg = (f"{conf_path}: {unknown[0]!r} is not a scan other than the reference {ref!r} "
                   f"(scans: {', '.join(poses)})")
            raise InvalidInputError(msg)
        sources = wanted
    if not (root / ref).is_file():
        msg = f"{root / ref}: no such file (the reference scan)"
        raise InvalidInputError(msg)
    absent = [n for n in sources if not (root / n).is_file()]
    if absent:
        if missing == "error":
            msg = (f"{root / absent[0]}: no such file ({len(absent)} of {len(sources)} scans listed in "
                   f"{conf_path.name} are absent; missing='skip' leaves them out)")
            raise InvalidInputError(msg)
        log.info("%s: %d scans of %s absent: %s", root, len(absent), conf_path.name, ", ".join(absent))
        sources = [n for n in sources if n not in absent]
    name = prefix or conf_path.stem
    return _stanford_pairs(root, poses, ref, sources, name, rot, trans)


def _stanford_pairs(root: Path, poses: dict[str, NDArray[np.float64]], ref: str, sources: list[str],
                    name: str, rot: float, trans: float) -> Iterator[Pair]:
    target = read_points(root / ref)
    for s in sources:
        t_ts = np.asarray(np.linalg.solve(poses[ref], poses[s]), dtype=np.float64)
        yield Pair(f"{name}_{Path(s).stem}_{Path(ref).stem}", read_points(root / s), target, t_ts, rot, trans)


# ---------------------------------------------------------------------------------------------
# ETH / ASL laser registration datasets (Pomerleau et al. 2012)


def _csv_header(path: Path) -> tuple[list[str], str, list[str]]:
    """The lower-cased column names of a CSV file, its header line, and all its lines."""
    lines = _lines(path)[1]
    if not lines or not lines[0].strip():
        msg = f"{path}: empty file (expected a CSV header line)"
        raise InvalidInputError(msg)
    return [h.strip().lower() for h in lines[0].split(",")], lines[0], lines


def read_eth_points(path: str | Path) -> NDArray[np.float64]:
    """The (N, 3) float64 points of an ASL/ETH dataset CSV scan (``Hokuyo_<k>.csv`` in the
    scanner frame, ``PointCloud<k>.csv`` in the global frame): a header line naming the columns
    (``x``, ``y`` and ``z`` among them, any order; others ignored), then one point per line,
    comma-separated."""
    p = Path(path)
    header, first, lines = _csv_header(p)
    cols = []
    for c in ("x", "y", "z"):
        if c not in header:
            msg = f"{p}: the header has no {c!r} column (header: {first.strip()[:120]!r})"
            raise InvalidInputError(msg)
        cols.append(header.index(c))
    if not any(line.strip() and not line.lstrip().startswith("#") for line in lines[1:]):
        # (before loadtxt, which would warn about it first)
        msg = f"{p}: the file holds no points"
        raise InvalidInputError(msg)
    try:
        arr = np.loadtxt(p, delimiter=",", skiprows=1, usecols=cols, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        msg = f"{p}: not a CSV table of numbers under its header ({exc})"
        raise InvalidInputError(msg) from None
    if arr.shape[0] == 0:
        msg = f"{p}: the file holds no points"
        raise InvalidInputError(msg)
    return np.ascontiguousarray(arr)


def read_eth_poses(path: str | Path, *,
                   tol: float = ORTHONORMAL_TOLERANCE) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                                               NDArray[np.float64]]:
    """``(ids (K,), timestamps (K,), poses (K, 4, 4))`` of an ASL/ETH pose file such as
    ``pose_scanner_leica.csv``: a header ``poseId, timestamp, T00, T01, ..., T33``, then one line
    per scan: its number, its time and the row-major 4x4 ``T_world_scan`` (the scanner's pose in
    the global frame: ``PointCloud<k> = T @ Hokuyo_<k>``). Columns are found by these header
    names; a file without them must have the 18 columns in that order."""
    p = Path(path)
    header, _, _ = _csv_header(p)
    names = ["poseid", "timestamp"] + [f"t{r}{c}" for r in range(4) for c in range(4)]
    if all(n in header for n in names):
        cols = [header.index(n) for n in names]
    elif len(header) == 18 and not any(_is_float(h) for h in header[2:]):
        cols = list(range(18))
    else:
        msg = (f"{p}: expected a header 'poseId, timestamp, T00, ..., T33' (18 columns), "
               f"got {len(header)} columns")
        raise InvalidInputError(msg)
    ids: list[int] = []
    stamps: list[float] = []
    poses: list[NDArray[np.float64]] = []
    for lineno, line in enumerate(_lines(p)[1][1:], start=2):
        words = [w.strip() for w in line.split(",")]
        if not line.strip():
            continue
        where = f"{p} line {lineno}"
        if len(words) <= max(cols):
            msg = f"{where}: {len(words)} columns, the header has {len(header)}"
            raise InvalidInputError(msg)
        values = _floats([words[c] for c in cols], where)
        if not math.isfinite(values[0]) or values[0] != int(values[0]):
            msg = f"{where}: poseId {words[cols[0]]!r} is not an integer"
            raise InvalidInputError(msg)
        if not math.isfinite(values[1]):
            msg = f"{where}: timestamp {words[cols[1]]!r} is not a finite number"
            raise InvalidInputError(msg)
        ids.append(int(values[0]))
        stamps.append(values[1])
        poses.append(_as_pose(np.reshape(values[2:], (4, 4)), where, tol))
    if not ids:
        msg = f"{p}: the file holds no poses"
        raise InvalidInputError(msg)
    if len(set(ids)) != len(ids):
        msg = f"{p}: poseIds repeat ({len(ids)} lines, {len(set(ids))} distinct ids)"
        raise InvalidInputError(msg)
    return np.asarray(ids, dtype=np.int64), np.asarray(stamps), np.asarray(poses)


_ETH_PREFIX = {"local": "Hokuyo_", "global": "PointCloud"}


def eth_sequence(root: str | Path, *, frame: Literal["local", "global"] = "local",
                 poses: str | Path | None = None, rot_tol_deg: float = 5.0, trans_tol: float = 0.3,
                 name: str | None = None) -> ScanSequence:
    """An ASL/ETH laser registration sequence (Pomerleau et al. 2012: Apartment, ETH Hauptgebaude,
    Stairs, Mountain plain, Gazebo, Wood), read lazily.

    ``root``: a sequence folder with ``local_frame/`` and ``global_frame/`` (as distributed), or
    a folder holding the CSV scans directly. ``frame="local"`` reads ``Hokuyo_<k>.csv`` (scanner
    frame) with ``T_world_scan`` from the pose file; ``frame="global"`` reads
    ``PointCloud<k>.csv``, already in the global frame, so every pose is the identity. Scans
    are matched to pose lines by number (``Hokuyo_7.csv`` <-> poseId 7); timestamps come from
    the pose file. ``poses``: the pose file (default: the first ``pose_scanner_leica.csv`` found
    in the scan folder, ``global_frame/``, ``local_frame/``, ``leica/`` or ``root``).

    Default tolerances 5 deg / 0.3 m. Raises :class:`InvalidInputError` when no scans are found,
    when a scan has no pose line, and for unreadable pose files."""
    base = _existing_dir(root, "ETH laser registration sequence")
    if frame not in _ETH_PREFIX:
        msg = f"frame must be 'local' or 'global', got {frame!r}"
        raise InvalidInputError(msg)
    rot, trans = _tolerances(rot_tol_deg, trans_tol)
    prefix = _ETH_PREFIX[frame]
    pattern = re.compile(rf"{prefix}(\d+)\.csv$")
    scan_dir = next((d for d in (base / f"{frame}_frame", base) if d.is_dir() and any(
        pattern.match(f.name) for f in d.iterdir())), None)
    if scan_dir is None:
        msg = f"{base}: no {prefix}<k>.csv scans in {base.name}/{frame}_frame/ or {base.name}/"
        raise InvalidInputError(msg)
    found = sorted(((int(m.group(1)), f) for f in scan_dir.iterdir() if (m := pattern.match(f.name))),
                   key=lambda kf: kf[0])
    indices = [k for k, _ in found]
    files = [f for _, f in found]
    pose_file = Path(poses) if poses is not None else next(
        (c for d in (scan_dir, base / "global_frame", base / "local_frame", base / "leica", base)
         if (c := d / "pose_scanner_leica.csv").is_file()), None)
    stamps: NDArray[np.float64] | None = None
    world: NDArray[np.float64] | None = None
    if pose_file is not None:
        ids, all_stamps, all_poses = read_eth_poses(pose_file)
        row = {int(i): r for r, i in enumerate(ids)}
        absent = [k for k in indices if k not in row]
        if absent:
            msg = (f"{pose_file}: {len(ids)} poses (ids {ids.min()}-{ids.max()}), but {scan_dir} has "
                   f"{len(indices)} scans and {len(absent)} of them have no pose "
                   f"(first: {prefix}{absent[0]}.csv)")
            raise InvalidInputError(msg)
        rows = [row[k] for k in indices]
        stamps = all_stamps[rows]
        world = all_poses[rows] if frame == "local" else np.repeat(np.eye(4)[None], len(rows), axis=0)
    elif frame == "global":
        world = np.repeat(np.eye(4)[None], len(files), axis=0)
    else:
        log.info("%s: no pose_scanner_leica.csv found: scans without poses", base)
    return ScanSequence(name or f"eth_{base.name}", tuple(files), tuple(indices), stamps, world, rot, trans,
                        reader=read_eth_points)


# ---------------------------------------------------------------------------------------------
# a generic folder of scans


def read_tum_poses(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(timestamps (K,), poses (K, 4, 4))`` of a TUM trajectory file: lines
    ``timestamp tx ty tz qx qy qz qw`` (``#`` comments allowed), the pose of the sensor in the
    world, ``T_world_scan`` (Hamilton quaternion, scalar last; normalised after checking its norm
    is 1 within 1e-3)."""
    p = Path(path)
    stamps: list[float] = []
    poses: list[NDArray[np.float64]] = []
    for lineno, line in enumerate(_lines(p)[1], start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        where = f"{p} line {lineno}"
        if len(words) != 8:
            msg = f"{where}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(words)}"
            raise InvalidInputError(msg)
        ts, tx, ty, tz, qx, qy, qz, qw = _floats(words, where)
        if not math.isfinite(ts):
            msg = f"{where}: timestamp {words[0]!r} is not a finite number"
            raise InvalidInputError(msg)
        q = np.array([qx, qy, qz, qw])
        norm = float(np.linalg.norm(q))
        if not np.isfinite(q).all() or abs(norm - 1.0) > 1e-3:
            msg = (f"{where}: quaternion (qx qy qz qw) = ({qx:g} {qy:g} {qz:g} {qw:g}) "
                   f"has norm {norm:g}, expected 1")
            raise InvalidInputError(msg)
        x, y, z, w = q / norm
        t = np.eye(4)
        t[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        t[:3, 3] = (tx, ty, tz)
        stamps.append(ts)
        poses.append(_as_pose(t, where))
    if not poses:
        msg = f"{p}: the file holds no poses"
        raise InvalidInputError(msg)
    return np.asarray(stamps), np.asarray(poses)


def _pose_format(path: Path) -> Literal["kitti", "tum"]:
    for lineno, line in enumerate(_lines(path)[1], start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) == 12:
            return "kitti"
        if len(words) == 8:
            return "tum"
        msg = (f"{path} line {lineno}: {len(words)} numbers; a pose file has 12 per line (KITTI: row-major "
               f"3x4 [R | t]) or 8 (TUM: timestamp tx ty tz qx qy qz qw)")
        raise InvalidInputError(msg)
    msg = f"{path}: the file holds no poses"
    raise InvalidInputError(msg)


def folder_sequence(folder: str | Path, poses: str | Path | None = None, *, pattern: str | None = None,
                    pose_format: Literal["auto", "kitti", "tum"] = "auto", rot_tol_deg: float = 5.0,
                    trans_tol: float = 0.6, name: str | None = None) -> ScanSequence:
    """A folder of scan files (any format :func:`~registration.io.read_points` reads) in name order
    (digit runs compare as numbers: ``scan_2`` before ``scan_10``), with optional poses.

    ``pattern``: a glob for the scans (e.g. ``"*.pcd"``); None takes every file with a point
    suffix (``.ply``, ``.pcd``, ``.bin``, ...) but the pose file, and refuses a folder mixing
    suffixes. ``poses``: one ``T_world_scan`` per scan, in the scans' order, as KITTI-style lines
    of 12 numbers (row-major 3x4) or TUM lines ``timestamp tx ty tz qx qy qz qw`` (which also give
    the timestamps); ``pose_format="auto"`` tells them apart by the count of numbers. The count
    of poses must equal the count of scans. Scan ``index`` is the position in name order.
    Default tolerances 5 deg / 0.6 (scan units)."""
    root = _existing_dir(folder, "scans")
    rot, trans = _tolerances(rot_tol_deg, trans_tol)
    pose_path = Path(poses) if poses is not None else None
    if pattern is not None:
        files = [f for f in root.glob(pattern) if f.is_file()]
    else:
        files = [f for f in root.iterdir() if f.is_file() and f.suffix.lower() in POINT_SUFFIXES]
    if pose_path is not None:  # the pose file is never a scan, even when the pattern matches it
        files = [f for f in files if f.resolve() != pose_path.resolve()]
    if pattern is None:
        suffixes = sorted({f.suffix.lower() for f in files})
        if len(suffixes) > 1:
            msg = (f"{root}: scans of {len(suffixes)} kinds ({', '.join(suffixes)}); pass pattern= "
                   f"(e.g. '*{suffixes[0]}') to say which files are scans")
            raise InvalidInputError(msg)
    files.sort(key=_natural_key)
    if not files:
        what = f"matching {pattern!r}" if pattern else f"with a point suffix ({', '.join(POINT_SUFFIXES)})"
        msg = f"{root}: no scan files {what}"
        raise InvalidInputError(msg)
    stamps: NDArray[np.float64] | None = None
    world: NDArray[np.float64] | None = None
    if pose_path is not None:
        fmt = _pose_format(pose_path) if pose_format == "auto" else pose_format
        if fmt == "kitti":
            world = read_kitti_poses(pose_path)
        elif fmt == "tum":
            stamps, world = read_tum_poses(pose_path)
        else:
            msg = f"pose_format must be 'auto', 'kitti' or 'tum', got {pose_format!r}"
            raise InvalidInputError(msg)
        if len(world) != len(files):
            msg = f"{pose_path}: {len(world)} poses, but {root} has {len(files)} scans"
            raise InvalidInputError(msg)
    return ScanSequence(name or root.name, tuple(files), tuple(range(len(files))), stamps, world, rot, trans)


# ---------------------------------------------------------------------------------------------
# one pair from files


def load_pair(name: str, source: str | Path, target: str | Path, T_target_source: str | Path | ArrayLike, *,
              rot_tol_deg: float, trans_tol: float) -> Pair:
    """A pair from two scan files and its ground truth: a 4x4 text file
    (:func:`~registration.poses.read_pose`), a ``.npy`` 4x4 array, or the matrix itself, mapping
    source points into the target frame."""
    rot, trans = _tolerances(rot_tol_deg, trans_tol)
    pose = _pose_from(T_target_source, f"pair {name}: T_target_source")
    return Pair(name, read_points(source), read_points(target), pose, rot, trans)


# ---------------------------------------------------------------------------------------------
# registry and the shared real pairs

LOADERS: dict[str, Callable[..., Any]] = {
    "kitti": kitti_sequence,
    "3dmatch": threedmatch_pairs,
    "3dlomatch": threedlomatch_pairs,
    "stanford": stanford_pairs,
    "eth": eth_sequence,
    "folder": folder_sequence,
    "rosbag": rosbag_scans,
}
"""Dataset name -> loader; each takes the dataset's path first. ``kitti``, ``eth`` and ``folder``
return a :class:`ScanSequence`, ``rosbag`` an iterator of :class:`Scan` (feed either, with poses,
to :func:`pairs_from_sequence`); ``3dmatch``, ``3dlomatch`` and ``stanford`` an iterator of
:class:`~registration.pairs.Pair`."""


def shared_pairs(data_dir: str | Path, names: Iterable[str] | None = None) -> Iterator[Pair]:
    """The project's shared real pairs (:data:`registration.pairs.SHARED_PAIRS`, or those in
    ``names``, in that order) from the shared data folder, built through the loaders: the same
    names, scans, ground truth and tolerances as :func:`registration.pairs.load_shared_pair`.

    KITTI pairs come from :func:`kitti_sequence` on the flat ``kitti00_patchworkpp`` folder
    with the SemanticKITTI poses and :data:`KITTI_00_TR_VELO_CAM0`; 3DMatch ``4_0`` from the
    scene's ``gt.log``; the bunny pairs from ``bun.conf``; ``hdl`` and ``3dmatch_6_0`` (single
    pairs, not datasets) from their files via :func:`load_pair`."""
    data = _existing_dir(data_dir, "shared data")
    chosen = list(SHARED_PAIRS if names is None else names)
    unknown = [n for n in chosen if n not in SHARED_PAIRS]
    if unknown:
        msg = f"unknown shared pair {unknown[0]!r}; known: {', '.join(SHARED_PAIRS)}"
        raise InvalidInputError(msg)
    return _shared_pairs(data, chosen)


def _shared_pairs(data: Path, chosen: list[str]) -> Iterator[Pair]:
    for name in chosen:
        if name.startswith("kitti_"):
            i, j = (int(x) for x in name.split("_")[1:3])
            root = data / "kitti00_patchworkpp"
            seq = kitti_sequence(root, poses=root / "semantic_kitti_poses_00.txt",
                                 calib=KITTI_00_TR_VELO_CAM0)
            pair = next(pairs_from_sequence(seq, [(j, i)]))
        elif name == "hdl":
            root = data / "hdl_lidar_small_gicp"
            pair = load_pair(name, root / "source.ply", root / "target.ply", root / "T_target_source.txt",
                             rot_tol_deg=5.0, trans_tol=0.6)
        elif name == "3dmatch_4_0":
            pair = next(threedmatch_pairs(data / "3dmatch_redkitchen_teaser", select=[(4, 0)]))
        elif name == "3dmatch_6_0":
            root = data / "3dmatch_redkitchen_geotransformer_demo"
            pair = load_pair(name, root / "src.npy", root / "ref.npy", root / "gt.npy",
                             rot_tol_deg=15.0, trans_tol=0.3)
        else:  # bunny_045, bunny_315
            k = name.split("_")[1]
            pair = next(stanford_pairs(data / "stanford_bunny_range_scans", select=[f"bun{k}.ply"]))
        yield dataclasses.replace(pair, name=name)
