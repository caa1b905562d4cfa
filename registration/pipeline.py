"""The registration pipeline: one call from two scans to a transform that says if it can be trusted.

Preprocess -> voxel downsample -> normals -> FPFH -> matching -> correspondence RANSAC -> ICP ->
validation. Each stage is also a public function (see :mod:`registration.preprocess`,
:mod:`registration.features`, :mod:`registration.matching`,
:mod:`registration.global_registration`, :mod:`registration.refine`); only this module reads
the configuration.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from .errors import InvalidInputError, NoConsensusError
from .poses import rigid_pose
from .robust.models import as_float_array, validate_points
from .settings import Settings
from .visualize import IcpCallback, Visualizer

if TYPE_CHECKING:
    from .matching import Correspondences
    from .robust import RansacResult

__all__ = [
    "RegistrationConfig",
    "PreprocessConfig",
    "FeatureConfig",
    "MatchingConfig",
    "GlobalConfig",
    "RefineConfig",
    "ValidationConfig",
    "RecoveryConfig",
    "RegistrationResult",
    "register",
    "prepare_target",
    "PreparedTarget",
    "TargetLevel",
    "preparation_key",
    "choose_voxel_size",
    "match_scan_features",
    "FeatureMatches",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
_INT32 = 2**31 - 1  # Open3D's and the engine's integer arguments: larger ones fail there, not here


class PreprocessConfig(Settings):
    min_range: float | None = Field(None, ge=0)  # metres from the sensor origin
    max_range: float | None = Field(None, gt=0)
    remove_ground: bool = False


class FeatureConfig(Settings):
    normal_radius: float = Field(2.0, gt=0)  # in voxel sizes
    fpfh_radius: float = Field(5.0, gt=0)  # in voxel sizes
    normal_max_nn: int = Field(30, ge=3, le=1000)  # neighbours per point: memory of points x max_nn
    fpfh_max_nn: int = Field(100, ge=3, le=1000)


class MatchingConfig(Settings):
    # One-way top-3 rather than mutual nearest neighbours: on half of a 3DMatch fragment the
    # mutual filter kept 10 true matches of 188, the three nearest 106 of 3,291 (and the global
    # stage solved 3/3 displacements instead of 1/3), at no cost on the other real pairs.
    mutual: bool = False
    ratio: float | None = Field(None, gt=0, le=1)
    top_k: int = Field(3, ge=1, le=10)
    min_correspondences: int = Field(30, ge=3, le=_INT32)  # fewer mutual matches: fall back to one-way


class GlobalConfig(Settings):
    sampler: Literal["auto", "compatibility", "prosac", "uniform"] = "auto"
    threshold: float = Field(1.5, gt=0)  # inlier distance, in voxel sizes
    edge_length_ratio: float = Field(0.9, ge=0, lt=1)
    confidence: float = Field(0.999, gt=0, lt=1)
    # both per run of the engine: each estimate ("auto": the uniform and the graph-guided run),
    # each alternative and each rival search has its own
    max_iterations: int = Field(100_000, ge=1, le=_INT32)
    time_budget: float | None = Field(None, gt=0)
    max_correspondences: int = Field(8000, ge=3, le=10_000_000)  # the best by quality are kept
    # the compatibility graph's nodes (global_registration.graph_candidates: half the most
    # compatible with 500 random correspondences, half the best by feature quality). Over the
    # benchmark's 36 real and 60 simulated runs (before the second estimate per scale) 1,500
    # gave 74 trusted right poses, 1,000 gave 72; the global stage's median on the real runs
    # was 17 ms against 15 ms
    graph_size: int = Field(1500, ge=3, le=20_000)  # a dense graph_size^2 matrix: 400 MB at the limit
    # "auto": uniform sampling first, this long (the real pairs the uniform sampler solves stop
    # within 1,200; the rest is time lost before the graph sampler on low inlier ratios)
    uniform_iterations: int = Field(2_000, ge=1, le=_INT32)
    # global estimates more per scale when a pose does not validate, each on the correspondences
    # that no pose tried so far explains
    alternatives: int = Field(1, ge=0, le=100)


class RefineConfig(Settings):
    method: Literal["point_to_plane", "gicp", "kiss", "none"] = "point_to_plane"
    # ICP runs on the clouds of the scale the global estimate came from, then on those of
    # voxel_size (normals reused from the feature stage)
    distance: float = Field(2.0, gt=0)  # correspondence distance, in voxel sizes of the clouds ICP runs on
    max_iterations: int = Field(30, ge=1, le=10_000)
    # ICP stops when an iteration changes its fitness by less than this and its inlier RMSE by
    # less than this many correspondence distances (Open3D's test is on absolute changes: the
    # fixed 1e-6 m it replaces was far tighter at KITTI's scale than at the bunny's). 1e-4 cut
    # the refine stage of six KITTI runs from 699 to 466 ms for pose changes of about 1 mm and
    # 0.002 deg
    convergence: float = Field(1e-4, gt=0, lt=1)


class ValidationConfig(Settings):
    """When a result is trusted: enough feature correspondences agree with the refined pose,
    enough of the source overlaps the target, and ICP moved the global estimate only a little."""

    min_inliers: int = Field(10, ge=3, le=_INT32)
    min_inlier_ratio: float = Field(0.005, ge=0, le=1)
    min_fitness: float = Field(0.3, ge=0, le=1)  # a wrong indoor pose with 19 agreeing matches had 0.24
    # agreeing matches off their dominant plane: two LiDAR scans of different streets, their
    # grounds aligned, had 61 agreeing matches, 10 of them off the ground; wrong poses of half
    # 3DMatch fragments 1-7; right poses of the real pairs 48 and more, of half 3DMatch
    # fragments at the coarse scale 15-24 (a thin margin, measured on few pairs)
    min_off_plane_inliers: int = Field(12, ge=0, le=_INT32)
    # smallest / largest eigenvalue of the point-to-plane information of the overlap (see
    # _constraint_ratio): a plane, a corridor or a sphere leaves a direction unconstrained
    # (synthetic ones: 0.0001-0.0013); the real pairs had 0.079-0.39 (their crops' right poses
    # 0.038 and more), simulated streets 0.028-0.39. Wrong poses on simulated streets with a
    # short source scan passed every other check at 0.0214-0.0237: a thin margin, from 96 runs
    min_constraint_ratio: float = Field(0.025, ge=0, le=1)
    # agreeing matches over the most that poses with the dominant plane still aligned (turned
    # and slid along it) get by chance: two unrelated streets with aligned grounds 2.2 (73 / 33);
    # right poses of the real pairs 7.7-103, of simulated streets 3.8 and more
    min_chance_ratio: float = Field(3.0, ge=0)
    # ICP from a caller's guess has no feature correspondences to vouch for it, and two
    # unrelated LiDAR scans overlap by their ground alone up to a fitness of about 0.35
    init_min_fitness: float = Field(0.5, ge=0, le=1)
    max_refine_rotation_deg: float = Field(10.0, gt=0)  # ICP may correct the global estimate this much
    # A rival: the global estimate run again on the correspondences the accepted pose does not
    # explain. One that explains at least this share of the accepted pose's global inliers, at a
    # pose more than max_refine_rotation_deg or rival_separation voxels away, and that after ICP
    # keeps this share of the accepted pose's fitness, makes the scene
    # ambiguous: the result is not trusted (a two-fold symmetric scene, whichever turn comes out;
    # simulated streets seen 30 m apart whose poses 9 degrees and 17 m, or 180 degrees, off passed
    # every other check). None: no rival is sought. The real pairs' rivals had 0.05-0.62 of the
    # raw agreement, except a 50 % 3DMatch crop's (0.89-0.94), which fell to 0.6 of the right
    # pose's fitness under ICP.
    max_rival_ratio: float | None = Field(0.8, gt=0, le=1)
    # A rival with at least this share of the raw agreement (and far enough away) is refined and
    # judged by its fitness against max_rival_ratio; below max_rival_ratio of the raw agreement it
    # must also keep this share of the accepted pose's inliers after ICP. Set to max_rival_ratio
    # or above, only rivals with that share of the raw agreement are refined (the rule before
    # this setting existed). A cube's 24 turns split
    # the matches among them: its best rival had 0.61-0.77 of the raw agreement, and kept all of
    # the fitness and 0.81 and more of the inliers
    rival_refine_ratio: float = Field(0.5, gt=0, le=1)
    rival_separation: float = Field(3.0, gt=0)  # voxels of the scale the estimate came from


class RecoveryConfig(Settings):
    """The last search, when no scale's estimate validates: up to ``poses`` distinct poses that
    the coarsest scale's correspondences support (local maxima of their inlier count, not only
    the highest: :func:`~registration.global_registration.pose_hypotheses`), each refined by ICP
    at that scale and ranked by feature agreement (how many source points meet, under the pose,
    a target point with a like FPFH descriptor, at the finest scale).
    The ``refined`` first are refined to the finest scale; the one that then agrees most
    replaces the estimate when it agrees more than it. The result stays ``success=False``: the
    best estimate, not a validated one. On a 30 % crop of a 3DMatch fragment, turned floors
    gather more matches than the right pose; by agreement the right pose led in each of the
    benchmark's three displacements, 430-470 points against 344-440 for the next (the right
    turn 1.6 m off, in two of them). ``poses=0`` turns the search off.

    ``deadline`` (seconds after the registration started; None: none) stops the search: past
    it, the search does not start, and no more poses get ICP (the best supported come first);
    the best of those refined to the finest scale is what it found (none: the estimate stays).
    A refinement (tens to hundreds of ms) is not started with less time left than the slowest
    one before it took; one started runs to its end. The draw of poses is not cut: ``samples``
    bounds it (0.1-0.2 s per 20,000). The service sets it from a request's deadline."""

    poses: int = Field(32, ge=0, le=1000)
    samples: int = Field(20_000, ge=1, le=200_000)  # compatible triples drawn: 0.1 s and 2 MB per 20,000
    refined: int = Field(6, ge=1, le=1000)
    deadline: float | None = Field(None, gt=0)


class RegistrationConfig(Settings):
    """Everything :func:`register` can be told. ``voxel_size`` (scan units) sets the scale of
    every stage; None chooses it from the scans' extent and density."""

    voxel_size: float | None = Field(None, gt=0)
    voxel_points: int = Field(12_000, ge=100, le=100_000_000)  # without voxel_size: points left in the larger scan
    # coarse to fine: the global stage runs at these multiples of voxel_size, coarsest first, and
    # the first result that validates is kept (refined by ICP at voxel_size); (1.0,) runs once
    scales: tuple[Annotated[float, Field(gt=0)], ...] = Field((2.5, 1.0), min_length=1)
    seed: int | None = Field(0, ge=0, le=2**63 - 1)
    preprocess: PreprocessConfig = PreprocessConfig()
    features: FeatureConfig = FeatureConfig()
    matching: MatchingConfig = MatchingConfig()
    global_: GlobalConfig = Field(GlobalConfig(), alias="global")
    refine: RefineConfig = RefineConfig()
    validation: ValidationConfig = ValidationConfig()
    recovery: RecoveryConfig = RecoveryConfig()

    model_config = Settings.model_config | {"populate_by_name": True}


@dataclass(frozen=True, slots=True)
class RegistrationResult:
    """``transformation`` (4x4 ``T_target_source``) maps source points into the target frame.

    ``fitness`` is the share of (downsampled) source points with a target point within the
    final correspondence distance, ``inlier_rmse`` their RMS distance; ``num_correspondences``
    the feature correspondences and ``num_inliers`` those the final transform explains (within
    ``refine.distance`` voxel sizes of the scale they were matched at: the matched points are
    that scale's voxel centroids, so the finest scale's distance would be too strict for them);
    ``success`` the validity test (when False, ``transformation`` is the recovery search's pose
    when it agreed more, see :class:`RecoveryConfig` and ``diagnostics["recovery"]``, else the
    last pose refused at the finest scale tried, or the translation between the scans'
    centroids when that scale estimated none); ``information`` the 6x6 information matrix of
    the final inliers;
    ``timings`` seconds per stage; ``diagnostics`` what each stage found.
    """

    transformation: FloatArray
    fitness: float
    inlier_rmse: float
    num_correspondences: int
    num_inliers: int
    success: bool
    information: FloatArray
    timings: dict[str, float] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "transformation": np.asarray(self.transformation).tolist(),
            "success": self.success,
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "num_inliers": self.num_inliers,
            "num_correspondences": self.num_correspondences,
            "timings": dict(self.timings),
        }


def choose_voxel_size(source: FloatArray, target: FloatArray, *, points_wanted: int = 12_000) -> float:
    """A voxel size that leaves about ``points_wanted`` points in the larger downsampled scan.

    Surfaces scale as the square of the voxel size, so a few corrections of
    ``v * sqrt(count / wanted)`` from a start at 1 % of the extent converge; they stop once
    the count is within 5 % of the wish. The larger scan is looked at in up to 200,000 evenly
    spaced points; when they are fewer than twice ``points_wanted``, the voxel is at least their
    median spacing.
    """
    from .preprocess import _checked_size, _voxel_accumulate

    big = source if source.shape[0] >= target.shape[0] else target
    big = validate_points(big, (3,), "source" if big is source else "target")
    if big.shape[0] > 200_000:
        big = big[:: big.shape[0] // 200_000 + 1]
    extent = float(np.linalg.norm(np.percentile(big, 98, axis=0) - np.percentile(big, 2, axis=0)))
    if extent <= 0:
        msg = "the scans have no extent: all points coincide"
        raise InvalidInputError(msg)
    v = extent / 100.0
    for _ in range(4):
        count = int(_voxel_accumulate(big, _checked_size(big, v))[2].shape[0])
        if abs(count - points_wanted) <= 0.05 * points_wanted:
            break
        v *= math.sqrt(count / points_wanted)
    if 2 * points_wanted > big.shape[0]:
        # the count cannot pass the scan's own: asked for more than half of it, the corrections
        # shrink the voxel by (count / wanted)^2 in all, far below the points' spacing (a
        # 400-point scan got 1e-6 of its extent, and no point had a neighbour for its features)
        v = max(v, _spacing(big))
    return float(v)


def _spacing(points: FloatArray) -> float:
    """The median distance from a point to its nearest other point (asked of at most 2,000
    evenly spaced points; coincident points count once)."""
    from scipy.spatial import cKDTree

    pts = np.unique(points, axis=0)
    if pts.shape[0] < 2:
        return 0.0
    d, _ = cKDTree(pts).query(pts[:: -(-pts.shape[0] // 2000)], k=2)  # a ceiling: at most 2,000
    return float(np.median(d[:, 1]))


def _rotation_deg(r: FloatArray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


class _Scale:
    """The clouds of one voxel size, with their normals and features computed when first asked."""

    def __init__(self, src: FloatArray, tgt: FloatArray, voxel: float, fcfg: FeatureConfig) -> None:
        self.voxel = voxel
        self.fcfg = fcfg
        self._full = {"source": src, "target": tgt}
        self._points: dict[str, FloatArray] = {}
        self._normals: dict[str, FloatArray] = {}
        self._features: dict[str, NDArray[np.float32]] = {}
        self._target_tree: Any = None
        self._unit_features: tuple[NDArray[np.float32], NDArray[np.float32], float] | None = None
        self.correspondences: Correspondences | None = None  # the matches of the last attempt here

    @classmethod
    def with_target(cls, src: FloatArray, level: TargetLevel, fcfg: FeatureConfig) -> _Scale:
        """The source to be downsampled; the target's points, normals and features given."""
        s = cls(src, level.points, level.voxel_size, fcfg)
        s._points["target"] = level.points
        s._normals["target"] = level.normals
        s._features["target"] = level.features
        return s

    def points(self, name: str) -> FloatArray:
        from .preprocess import _checked_size, _downsample

        if name not in self._points:  # the full clouds were validated by register()
            full = self._full[name]
            self._points[name] = _downsample(full, _checked_size(full, self.voxel))
        return self._points[name]

    def target_tree(self) -> Any:
        """A scipy ``cKDTree`` of the target's points, for the measures of a pose."""
        from scipy.spatial import cKDTree

        if self._target_tree is None:
            self._target_tree = cKDTree(self.points("target"))
        return self._target_tree

    def normals(self, name: str) -> FloatArray:
        # Oriented towards the cloud's own centroid, which moves with the cloud: the features
        # (FPFH depends on the normals' signs) are then the same from any starting pose.
        from .preprocess import estimate_normals

        if name not in self._normals:
            pts = self.points(name)
            self._normals[name] = estimate_normals(pts, self.fcfg.normal_radius * self.voxel,
                                                   self.fcfg.normal_max_nn, orient_towards=pts.mean(axis=0))
        return self._normals[name]

    def features(self, name: str) -> NDArray[np.float32]:
        from .features import compute_fpfh

        if name not in self._features:
            self._features[name] = compute_fpfh(self.points(name), self.normals(name),
                                                self.fcfg.fpfh_radius * self.voxel, self.fcfg.fpfh_max_nn)
        return self._features[name]

    def agreement(self, t: FloatArray, dist: float, seed: int | None) -> int:
        """Feature agreement of the pose ``t``: how many source points, moved by it, have a
        target point within ``dist`` whose FPFH descriptor (unit length) is as close to theirs
        as the closest tenth of random source-target pairs (1,000 drawn with ``seed``). Under the
        right pose the overlap's points meet their own surroundings; a wrong pose that lays
        planes on planes meets unlike edges and corners."""
        from .features import valid_feature_mask

        if self._unit_features is None:
            fs, ft = (np.asarray(self.features(k), dtype=np.float32) for k in ("source", "target"))
            fs = fs / np.maximum(np.linalg.norm(fs, axis=1, keepdims=True), 1e-12)
            ft = ft / np.maximum(np.linalg.norm(ft, axis=1, keepdims=True), 1e-12)
            # all-zero descriptors (no neighbours within the radius) say nothing and would agree
            # with each other: they stay out of the pairs and out of the count (NaN distance)
            fs[~valid_feature_mask(fs)] = np.nan
            ft[~valid_feature_mask(ft)] = np.nan
            ok_s, ok_t = np.flatnonzero(np.isfinite(fs[:, 0])), np.flatnonzero(np.isfinite(ft[:, 0]))
            close = 0.0
            if ok_s.size and ok_t.size:
                rng = np.random.default_rng(seed)
                pick_s, pick_t = rng.choice(ok_s, size=1000), rng.choice(ok_t, size=1000)
                close = float(np.quantile(np.linalg.norm(fs[pick_s] - ft[pick_t], axis=1), 0.1))
            self._unit_features = (fs, ft, close)
        fs, ft, close = self._unit_features
        moved = self.points("source") @ t[:3, :3].T + t[:3, 3]
        d, idx = self.target_tree().query(moved, distance_upper_bound=dist)
        hit = np.flatnonzero(np.isfinite(d))
        with np.errstate(invalid="ignore"):
            return int((np.linalg.norm(fs[hit] - ft[idx[hit]], axis=1) < close).sum())


_NO_VISUALIZER = Visualizer()


def _add_time(timings: dict[str, float], stage: str, t0: float) -> None:
    timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


def _input_cloud(name: str, pts: Any, pcfg: PreprocessConfig) -> FloatArray:
    from .preprocess import crop_range, drop_nonfinite

    arr = as_float_array(pts, name)  # ragged rows, strings, complex numbers: refused
    if arr.ndim != 2 or arr.shape[-1] != 3:
        msg = f"{name} must have shape (N, 3), got {arr.shape}"
        raise InvalidInputError(msg)
    if arr.shape[0] and not np.isfinite(arr).all() and not np.isfinite(arr).all(axis=1).any():
        # said here, as the one error, rather than after drop_nonfinite's warning
        msg = f"{name} has 0 usable points: all {arr.shape[0]} have NaN or inf coordinates"
        raise InvalidInputError(msg)
    arr, _ = drop_nonfinite(arr)
    if pcfg.min_range is not None or pcfg.max_range is not None:
        arr, _ = crop_range(arr, pcfg.min_range, pcfg.max_range)
    if arr.shape[0] < 10:
        msg = f"{name} has {arr.shape[0]} usable points, need at least 10"
        raise InvalidInputError(msg)
    return validate_points(arr, (3,), name)


def _config(config: Any) -> RegistrationConfig:
    if config is None:
        return RegistrationConfig()
    if not isinstance(config, RegistrationConfig):
        msg = (f"config must be a RegistrationConfig or None, got {type(config).__name__} "
               f"(RegistrationConfig(**d) or RegistrationConfig.model_validate(d) makes one of a dict)")
        raise InvalidInputError(msg)
    return config


def _without_ground(name: str, pts: FloatArray, voxel: float, seed: int | None) -> FloatArray:
    from .preprocess import remove_ground

    kept, _, _ = remove_ground(pts, voxel / 2.0, seed=seed)
    if kept.shape[0] < 10:
        msg = (f"{name}: ground removal keeps {kept.shape[0]} of {pts.shape[0]} points, need at least 10 "
               f"(the scan is nearly all ground; set preprocess.remove_ground to false)")
        raise InvalidInputError(msg)
    return kept


@dataclass(frozen=True, eq=False)
class TargetLevel:
    """The target at one scale: (V, 3) downsampled ``points`` (voxel centroids, relative to the
    target's centroid), their (V, 3) unit ``normals`` and (V, 33) float32 FPFH ``features``."""

    voxel_size: float
    points: FloatArray
    normals: FloatArray
    features: NDArray[np.float32]

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + self.normals.nbytes + self.features.nbytes)


@dataclass(frozen=True, eq=False)
class PreparedTarget:
    """A target's half of :func:`register` done ahead of time, for registering many sources to
    one map: ``voxel_size`` (scale 1.0), a :class:`TargetLevel` per scale (its points relative
    to ``centroid``, (3,) in the target frame), the :func:`preparation_key` it was made for,
    the number of target points used and the seconds each step took."""

    key: tuple[Any, ...]
    voxel_size: float
    levels: dict[float, TargetLevel]
    num_points: int
    centroid: FloatArray
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return sum(lv.nbytes for lv in self.levels.values())


def preparation_key(config: RegistrationConfig, voxel_size: float) -> tuple[Any, ...]:
    """What a prepared target depends on: the voxel size, the scales (1.0 always), the feature
    and preprocessing settings, and the seed when ground removal (seeded RANSAC) is on."""
    pre = config.preprocess
    return (float(voxel_size), tuple(sorted(set(config.scales) | {1.0})), config.features.model_dump_json(),
            pre.model_dump_json(), config.seed if pre.remove_ground else None)


def prepare_target(target: Any, config: RegistrationConfig | None = None, *,
                   voxel_size: float | None = None) -> PreparedTarget:
    """Preprocess the (M, 3) ``target`` (target frame) once, for :func:`register`.

    ``voxel_size`` (else ``config.voxel_size``, else chosen from the target alone) is the fine
    scale; every scale of ``config.scales`` (and 1.0) gets its downsampled cloud, normals and
    features. ``register(source, prepared, config)`` then gives the result of
    ``register(source, target, config)`` with that voxel size, without the target's work.
    Raises :class:`InvalidInputError` for an unusable target."""
    cfg = _config(config)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    tgt = _input_cloud("target", target, cfg.preprocess)
    voxel = float(voxel_size if voxel_size is not None else
                  cfg.voxel_size if cfg.voxel_size is not None else
                  choose_voxel_size(tgt, tgt, points_wanted=cfg.voxel_points))
    if cfg.preprocess.remove_ground:
        tgt = _without_ground("target", tgt, voxel, cfg.seed)
    centroid = tgt.mean(axis=0)
    tgt = tgt - centroid
    scales = sorted(set(cfg.scales) | {1.0}, reverse=True)
    built = {s: _Scale(tgt, tgt, voxel * s, cfg.features) for s in scales}
    for s in scales:
        built[s].points("target")
    timings["preprocess"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    levels = {s: TargetLevel(built[s].voxel, built[s].points("target"), built[s].normals("target"),
                             built[s].features("target")) for s in scales}
    timings["features"] = time.perf_counter() - t0
    return PreparedTarget(preparation_key(cfg, voxel), voxel, levels, int(tgt.shape[0]), centroid, timings)


def register(source: Any, target: Any, config: RegistrationConfig | None = None, *,
             init: Any = None, visualizer: Visualizer | None = None) -> RegistrationResult:
    """Register ``source`` (N, 3) to ``target`` (M, 3): find ``T_target_source`` from any pose.

    ``init`` (4x4), if given, is a guess of ``T_target_source``: ICP runs from it first and its
    result is kept if it validates; otherwise (and without ``init``) the global estimate runs,
    coarse to fine over ``config.scales``: the first scale whose result validates is kept.
    Raises :class:`InvalidInputError` for unusable input; a registration that runs but finds no
    trustworthy transform returns ``success=False`` with the reason in ``diagnostics``.
    ``visualizer`` (e.g. :func:`registration.visualize.rerun_visualizer`) is shown every stage.
    ``target`` may be a :class:`PreparedTarget` (:func:`prepare_target`): its preprocessing and
    features are reused, at its voxel size.
    """
    from .preprocess import _checked_size

    cfg = _config(config)
    vis = visualizer if visualizer is not None else _NO_VISUALIZER
    vis.configuration(cfg)
    timings: dict[str, float] = {}
    diag: dict[str, Any] = {}
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    prepared = target if isinstance(target, PreparedTarget) else None
    src = _input_cloud("source", source, cfg.preprocess)
    if prepared is not None:
        if ((cfg.voxel_size is not None and cfg.voxel_size != prepared.voxel_size)
                or preparation_key(cfg, prepared.voxel_size) != prepared.key):
            msg = (f"the target was prepared at voxel size {prepared.voxel_size:g} with scales "
                   f"{prepared.key[1]} and other feature/preprocessing settings than this registration asks for")
            raise InvalidInputError(msg)
        tgt = prepared.levels[1.0].points + prepared.centroid  # what the visualiser shows
    else:
        tgt = _input_cloud("target", target, cfg.preprocess)
    t_guess = None
    if init is not None:
        t_guess = rigid_pose(init, "init")
    if prepared is not None:
        voxel = prepared.voxel_size
    elif cfg.voxel_size is not None:
        voxel = cfg.voxel_size
    else:
        voxel = choose_voxel_size(src, tgt, points_wanted=cfg.voxel_points)
    diag["voxel_size"] = voxel
    if cfg.preprocess.remove_ground:
        src = _without_ground("source", src, voxel, cfg.seed)
        if prepared is None:
            tgt = _without_ground("target", tgt, voxel, cfg.seed)
    vis.scans(src, tgt)
    # Each cloud about its own centroid from here on: coordinates of 10^6 m (UTM) keep their
    # precision, and the voxel grids move with the clouds. Transforms and the visualiser's
    # views are mapped back to the callers' frames at the end.
    c_src = src.mean(axis=0)
    c_tgt = prepared.centroid if prepared is not None else tgt.mean(axis=0)
    src, tgt = src - c_src, tgt - c_tgt
    for cloud in (src, tgt):  # said for the voxel size asked, before a scale's multiple of it
        _checked_size(cloud, voxel)
    if t_guess is not None:
        t_guess = _translation(-c_tgt) @ t_guess @ _translation(c_src)
    shown = vis
    if vis is not _NO_VISUALIZER:
        vis = _UncentredView(vis, c_src, c_tgt)
    timings["preprocess"] = time.perf_counter() - t0

    def finish(res: RegistrationResult) -> RegistrationResult:
        t = _translation(c_tgt) @ np.asarray(res.transformation) @ _translation(-c_src)
        info = _information_in_target_frame(np.asarray(res.information), c_tgt)
        out = _result(t, res.fitness, res.inlier_rmse, res.num_correspondences, res.num_inliers, res.success,
                      info, res.timings, res.diagnostics)
        return _shown(shown, src + c_src, out)

    scales: dict[float, _Scale] = {}

    def at(scale: float) -> _Scale:
        if scale not in scales:
            t0 = time.perf_counter()
            if prepared is not None:
                scales[scale] = _Scale.with_target(src, prepared.levels[scale], cfg.features)
            else:
                scales[scale] = _Scale(src, tgt, voxel * scale, cfg.features)
            _add_time(timings, "preprocess", t0)
        return scales[scale]

    fine = at(1.0)
    val = cfg.validation

    if t_guess is not None:  # the fast path: ICP from the caller's guess
        t0 = time.perf_counter()
        t_ref, fit, rmse, _, info = _refine(fine, fine, t_guess, cfg.refine, diag, vis.refinement())
        _add_time(timings, "refine", t0)
        diag["points"] = {k: int(fine.points(k).shape[0]) for k in ("source", "target")}
        if fit >= max(val.min_fitness, val.init_min_fitness):
            diag["path"] = "init"
            timings["total"] = time.perf_counter() - t_all
            return finish(_result(t_ref, fit, rmse, 0, 0, True, info, timings, diag))
        diag["init_rejected"] = {"fitness": fit}

    attempts: list[dict[str, Any]] = []
    diag["attempts"] = attempts
    result = None
    for scale in sorted(set(cfg.scales), reverse=True):
        level = at(scale)
        result = _attempt(level, fine, cfg, timings, attempts, vis)
        if result.success:
            break
    assert result is not None  # scales is never empty
    if not result.success and cfg.recovery.poses > 0:
        tried = [scales[s] for s in sorted(scales, reverse=True) if scales[s].correspondences is not None]
        if tried:
            result = _recover(tried[0], fine, cfg, timings, result, t_all)
    diag.update(result.diagnostics)
    timings["total"] = time.perf_counter() - t_all
    return finish(_result(result.transformation, result.fitness, result.inlier_rmse,
                          result.num_correspondences, result.num_inliers, result.success,
                          result.information, timings, diag))


def _translation(t: FloatArray) -> FloatArray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _information_in_target_frame(info: FloatArray, c_tgt: FloatArray) -> FloatArray:
    """The 6x6 information of a pose (twist (omega, v), open3d's order) estimated on the target
    moved by ``-c_tgt``, expressed in the target's own frame: a perturbation there has
    ``v' = v + [c]x omega``, so ``I' = A^-T I A^-1`` with ``A = [[I, 0], [[c]x, I]]``."""
    a_inv = np.eye(6)
    a_inv[3:, :3] = -_skew(c_tgt)
    return a_inv.T @ info @ a_inv


class _UncentredView(Visualizer):
    """Passes the pipeline's stages to ``inner`` in the callers' frames: clouds moved back by
    their centroids, transforms conjugated back."""

    def __init__(self, inner: Visualizer, c_src: FloatArray, c_tgt: FloatArray) -> None:
        self.inner, self.c_src, self.c_tgt = inner, c_src, c_tgt

    def _t(self, t: FloatArray) -> FloatArray:
        return _translation(self.c_tgt) @ np.asarray(t) @ _translation(-self.c_src)

    def configuration(self, config: Any) -> None:
        self.inner.configuration(config)

    def scans(self, source: FloatArray, target: FloatArray) -> None:
        self.inner.scans(source + self.c_src, target + self.c_tgt)

    def downsampled(self, voxel_size: float, source: FloatArray, target: FloatArray) -> None:
        self.inner.downsampled(voxel_size, source + self.c_src, target + self.c_tgt)

    def correspondences(self, source: FloatArray, target: FloatArray, source_idx: Any, target_idx: Any,
                        T_target_source: FloatArray, threshold: float) -> None:
        self.inner.correspondences(source + self.c_src, target + self.c_tgt, source_idx, target_idx,
                                   self._t(T_target_source), threshold)

    def global_estimate(self, T_target_source: FloatArray, source: FloatArray,
                        progress: tuple[tuple[int, int], ...]) -> None:
        self.inner.global_estimate(self._t(T_target_source), source + self.c_src, progress)

    def refinement(self) -> IcpCallback | None:
        cb = self.inner.refinement()
        if cb is None:
            return None
        return lambda i, t, fit, rmse: cb(i, self._t(t), fit, rmse)

    def timings(self, timings: dict[str, float]) -> None:
        self.inner.timings(timings)

    def result(self, T_target_source: FloatArray, source: FloatArray, summary: dict[str, Any]) -> None:
        self.inner.result(T_target_source, source, summary)

    def close(self) -> None:
        self.inner.close()


def _shown(vis: Visualizer, source: FloatArray, result: RegistrationResult) -> RegistrationResult:
    vis.timings(result.timings)
    summary = result.to_json()
    if "failure" in result.diagnostics:
        summary["failure"] = result.diagnostics["failure"]
    vis.result(np.asarray(result.transformation), source, summary)
    return result


def _refine(level: _Scale, fine: _Scale, t_init: FloatArray, rcfg: RefineConfig, diag: dict[str, Any],
            on_iteration: IcpCallback | None) -> tuple[FloatArray, float, float, int, FloatArray]:
    """ICP from ``t_init`` on ``level``'s clouds, then on the finest clouds when ``level`` is
    coarser; (transformation, fitness, inlier_rmse, correspondences, information) at the end,
    measured once, on the finest clouds."""
    from .refine import _cloud, _icp_step, evaluate_alignment

    dist = rcfg.distance * fine.voxel
    t = t_init
    iterations: list[int | None] = []  # None: not reported (no visualiser asked for every step)
    if rcfg.method != "none":
        # (point-to-plane ICP needs only the target's normals: the fine source's are not computed;
        # the coarse source alone would bias the result, its voxel centroids lie off curved surfaces)
        for lv in ((level, fine) if level is not fine else (fine,)):
            src_pc = _cloud(lv.points("source"), lv.normals("source") if rcfg.method == "gicp" else None)
            tgt_pc = _cloud(lv.points("target"), lv.normals("target") if rcfg.method != "kiss" else None)
            t, its = _icp_step(src_pc, tgt_pc, t, rcfg.distance * lv.voxel, lv.voxel, rcfg.method,
                               rcfg.max_iterations, True, on_iteration, convergence=rcfg.convergence)
            iterations.append(its)
    fit, rmse, ncorr, info = evaluate_alignment(fine.points("source"), fine.points("target"), t, dist,
                                                target_tree=fine.target_tree())
    if rcfg.method != "none":
        diag["icp"] = {"iterations": iterations, "fitness": fit, "inlier_rmse": rmse}
    return t, fit, rmse, ncorr, info


def _attempt(level: _Scale, fine: _Scale, cfg: RegistrationConfig, timings: dict[str, float],
             attempts: list[dict[str, Any]], vis: Visualizer) -> RegistrationResult:
    """Features, matching, global estimation, ICP and validation at one scale."""
    diag: dict[str, Any] = {"scale_voxel_size": level.voxel}
    attempts.append(diag)
    diag["points"] = {k: int(level.points(k).shape[0]) for k in ("source", "target")}

    def failed(why: str, n_corr: int = 0) -> RegistrationResult:
        diag["failure"] = why
        return _result(np.eye(4), 0.0, 0.0, n_corr, 0, False, np.zeros((6, 6)), {}, dict(diag))

    t0 = time.perf_counter()
    f_src, f_tgt = level.features("source"), level.features("target")
    _add_time(timings, "features", t0)

    t0 = time.perf_counter()
    gcfg = cfg.global_
    matched = match_scan_features(f_src, f_tgt, cfg.matching, gcfg.max_correspondences)
    _add_time(timings, "matching", t0)
    n_src, n_tgt = matched.valid_features
    diag["features"] = {"source": n_src, "target": n_tgt}
    if matched.mutual_matches is not None:
        diag["mutual_matches"] = matched.mutual_matches
    if matched.correspondences is None:
        return failed(f"features: {n_src} source / {n_tgt} target points have any neighbours")
    corr = matched.correspondences
    level.correspondences = corr
    n_corr = len(corr)

    src_d, tgt_d = level.points("source"), level.points("target")
    vis.downsampled(level.voxel, src_d, tgt_d)
    # The global estimate, and when its pose does not validate, up to gcfg.alternatives more on
    # the correspondences no pose tried so far explains (on a 30 % 3DMatch crop a pose that lays
    # the floor on the floor explains more matches than the right one).
    pool = np.arange(n_corr)
    rejected: list[dict[str, Any]] = []
    result: RegistrationResult | None = None
    for k in range(1 + gcfg.alternatives):
        tried = dict(diag)
        cand = corr if k == 0 else corr.subset(pool)
        t0 = time.perf_counter()
        try:
            glob = _estimate(src_d, tgt_d, cand, level.voxel, cfg)
        except (NoConsensusError, InvalidInputError) as exc:
            _add_time(timings, "global", t0)
            if result is None:
                return failed(f"global estimation: {exc}", n_corr)
            break
        _add_time(timings, "global", t0)
        result = _hypothesis(level, fine, cfg, timings, tried, vis, corr, glob)
        if result.success:
            break
        rejected.append({"global_inliers": glob.num_inliers, "failure": tried.get("failure")})
        explained = _agreeing(src_d, tgt_d, corr, np.asarray(glob.transformation), gcfg.threshold * level.voxel)
        pool = pool[~explained[pool]]
        if pool.size < 3:
            break
    assert result is not None
    diag.clear()
    diag.update(result.diagnostics)
    if len(rejected) > (0 if result.success else 1):
        diag["rejected_poses"] = rejected if result.success else rejected[:-1]
    return _result(result.transformation, result.fitness, result.inlier_rmse, result.num_correspondences,
                   result.num_inliers, result.success, result.information, {}, dict(diag))


@dataclass(frozen=True)
class FeatureMatches:
    """What :func:`match_scan_features` found: the ``correspondences`` (None when either scan
    has fewer than 3 valid features), the ``valid_features`` of (source, target), and
    ``mutual_matches``, the count of mutual matches when they were too few and the one-way
    ones replaced them (else None)."""

    correspondences: Correspondences | None
    valid_features: tuple[int, int]
    mutual_matches: int | None = None


def match_scan_features(f_src: NDArray[np.floating[Any]], f_tgt: NDArray[np.floating[Any]],
                        matching: MatchingConfig | None = None,
                        max_correspondences: int | None = None) -> FeatureMatches:
    """The matching stage of :func:`register`: the correspondences between the source features
    ``f_src`` (N, 33) and the target's ``f_tgt`` (M, 33), indices into them, as ``matching``
    says (mutual first when asked, one-way when those are fewer than its
    ``min_correspondences``), at most ``max_correspondences`` of them (the best by quality,
    in their order). Points with no neighbour within the FPFH radius have all-zero features,
    which match each other perfectly and mean nothing: they take no part."""
    from .features import valid_feature_mask
    from .matching import Correspondences, match_features

    mcfg = matching if matching is not None else MatchingConfig()
    v_src = np.flatnonzero(valid_feature_mask(f_src))
    v_tgt = np.flatnonzero(valid_feature_mask(f_tgt))
    valid = (int(v_src.size), int(v_tgt.size))
    if min(valid) < 3:
        return FeatureMatches(None, valid)

    def match(mutual: bool) -> Correspondences:
        c = match_features(f_src[v_src], f_tgt[v_tgt], mutual=mutual, ratio=mcfg.ratio, top_k=mcfg.top_k)
        return Correspondences(v_src[c.source_idx], v_tgt[c.target_idx], c.distance, c.quality)

    corr = match(mcfg.mutual)
    mutual_matches = None
    if mcfg.mutual and len(corr) < mcfg.min_correspondences:
        mutual_matches = len(corr)
        corr = match(False)
    if max_correspondences is not None and len(corr) > max_correspondences:
        keep = np.sort(np.argsort(-corr.quality, kind="stable")[:max_correspondences])
        corr = corr.subset(keep)
    return FeatureMatches(corr, valid, mutual_matches)


def _hypothesis(level: _Scale, fine: _Scale, cfg: RegistrationConfig, timings: dict[str, float],
                diag: dict[str, Any], vis: Visualizer, corr: Correspondences, glob: RansacResult) -> RegistrationResult:
    """ICP from the global estimate ``glob`` and the validation of its refined pose against all
    of the attempt's correspondences ``corr``; ``diag`` gets what they found."""
    gcfg = cfg.global_
    n_corr = len(corr)
    src_d, tgt_d = level.points("source"), level.points("target")
    t_glob = np.array(glob.transformation)
    diag["global"] = glob.summary()
    diag["global_inliers"] = glob.num_inliers
    vis.correspondences(src_d, tgt_d, corr.source_idx, corr.target_idx, t_glob, gcfg.threshold * level.voxel)
    vis.global_estimate(t_glob, src_d, glob.progress)

    t0 = time.perf_counter()
    t_ref, fit, rmse, _, info = _refine(level, fine, t_glob, cfg.refine, diag, vis.refinement())
    _add_time(timings, "refine", t0)

    # Validation: the refined pose must be supported by the feature correspondences (counted
    # again under it: a ground plane alone gives two unrelated LiDAR scans a fitness of 0.35,
    # but no correspondences), overlap the target, and keep the global estimate's rotation
    # (ICP may correct a rough estimate's translation by many voxels on a small overlap).
    t0 = time.perf_counter()
    val = cfg.validation
    dist = cfg.refine.distance * level.voxel
    inl = _agreeing(src_d, tgt_d, corr, t_ref, dist)
    final_inliers = int(inl.sum())
    diag["off_plane_inliers"] = _off_plane(src_d[corr.source_idx[inl]], level.voxel, cfg.seed)
    diag["chance_inliers"] = _chance_inliers(src_d[corr.source_idx], tgt_d[corr.target_idx], t_ref, dist,
                                             level.voxel, cfg.seed)
    delta = np.linalg.inv(t_glob) @ t_ref
    diag["constraint_ratio"] = _constraint_ratio(level.points("source"), fine, t_ref, cfg.refine.distance * fine.voxel)
    checks = {
        "inliers": final_inliers >= val.min_inliers,
        "inlier_ratio": final_inliers >= val.min_inlier_ratio * n_corr,
        "fitness": fit >= val.min_fitness,
        "off_plane_inliers": diag["off_plane_inliers"] >= val.min_off_plane_inliers,
        "constrained": diag["constraint_ratio"] >= val.min_constraint_ratio,
        "above_chance": final_inliers >= val.min_chance_ratio * diag["chance_inliers"],
        "refine_rotation": _rotation_deg(delta[:3, :3]) <= val.max_refine_rotation_deg,
    }
    if val.max_rival_ratio is not None and all(checks.values()):
        rival = _rival(src_d, tgt_d, corr, t_glob, inl, glob, level.voxel, cfg)
        if rival is not None:
            t_rival, strong, worth = rival.pop("transformation"), rival.pop("strong"), rival.pop("refine")
            if worth:
                # a rival with enough raw agreement: refined, does it stand as the accepted pose
                # does? (a 50 % crop of a 3DMatch room has wrong turns with 0.9x the agreement that
                # fall to a fitness of 0.33 under ICP against the right pose's 0.55; a symmetric
                # scene's twin keeps all of it)
                t_r, fit_r, _, _, _ = _refine(level, fine, t_rival, cfg.refine, {}, None)
                inliers_r = int(_agreeing(src_d, tgt_d, corr, t_r, dist).sum())
                rival.update(refined_fitness=round(float(fit_r), 4), refined_inliers=inliers_r)
                # (by fitness alone, whether or not the rival reaches min_fitness itself: a
                # simulated street's twin 5.9 m along it kept 0.98 of the fitness but 0.66 of the
                # inliers, another street's rival 0.87 of the fitness at 0.295, and the wrong pose
                # of each pair was trusted while the rival had to pass both)
                ambiguous = fit_r >= val.max_rival_ratio * fit
                if not strong:
                    # a weaker rival by its raw agreement must keep the features' support too: a
                    # cube's turns, which split the matches, kept 0.81-1.0 of the inliers; a
                    # simulated street seen turned by 174 degrees, 0.2 (and 0.92 of the fitness)
                    ambiguous = ambiguous and inliers_r >= val.rival_refine_ratio * final_inliers
                rival["ambiguous"] = bool(ambiguous)
            diag["rival"] = rival
            checks["unambiguous"] = not rival["ambiguous"]
    diag["checks"] = checks
    _add_time(timings, "validate", t0)
    ok = all(checks.values())
    if not ok:
        diag["failure"] = "validation: " + ", ".join(k for k, v in checks.items() if not v)
    return _result(t_ref, fit, rmse, n_corr, final_inliers, ok, info, {}, dict(diag))


def _recover(level: _Scale, fine: _Scale, cfg: RegistrationConfig, timings: dict[str, float],
             result: RegistrationResult, t_start: float) -> RegistrationResult:
    """``result``, or the best pose by feature agreement of :class:`RecoveryConfig`'s search on
    ``level``'s correspondences; unvalidated either way (``success`` False). ``t_start``: when
    the registration started (``time.perf_counter``), for the search's deadline."""
    from .global_registration import pose_hypotheses
    from .refine import _cloud, _icp_step

    rc, rcfg = cfg.recovery, cfg.refine
    corr = level.correspondences
    assert corr is not None
    src_d, tgt_d = level.points("source"), level.points("target")
    t_end = math.inf if rc.deadline is None else t_start + rc.deadline
    diag = dict(result.diagnostics)

    def unchanged(**why: Any) -> RegistrationResult:
        diag["recovery"] = {"replaced": False, **why}
        return _result(result.transformation, result.fitness, result.inlier_rmse, result.num_correspondences,
                       result.num_inliers, False, result.information, {}, diag)

    t0 = time.perf_counter()
    if t0 >= t_end:
        return unchanged(poses=0, refined=0, cut_by_deadline=True)
    # (it raises for bad arguments only, which the configuration's bounds rule out: not caught;
    # a rotation limit past 180 degrees holds every turn, as 180 does)
    poses = pose_hypotheses(src_d, tgt_d, corr, cfg.global_.threshold * level.voxel, count=rc.poses,
                            samples=rc.samples, graph_size=cfg.global_.graph_size,
                            separation=cfg.validation.rival_separation * level.voxel,
                            min_rotation_deg=min(cfg.validation.max_refine_rotation_deg, 180.0),
                            seed=cfg.seed)
    _add_time(timings, "global", t0)
    if not poses or time.perf_counter() >= t_end:
        return unchanged(poses=len(poses), refined=0, cut_by_deadline=bool(poses))
    t0 = time.perf_counter()  # (the finest scale's features exist unless scales leaves 1.0 out)
    for name in ("source", "target"):
        fine.features(name)
    _add_time(timings, "features", t0)
    dist = cfg.global_.threshold * fine.voxel

    def agreement(t: FloatArray) -> int:
        t0 = time.perf_counter()
        n = fine.agreement(t, dist, cfg.seed)
        _add_time(timings, "validate", t0)
        return n

    # ICP at the search's own scale first (a few ms each), as _refine's first step; the poses
    # come best supported first, so the deadline drops the least supported
    t0 = time.perf_counter()
    coarse: list[FloatArray] = [pose for pose, _ in poses]
    if rcfg.method != "none" and level is not fine:
        src_pc = _cloud(src_d, level.normals("source") if rcfg.method == "gicp" else None)
        tgt_pc = _cloud(tgt_d, level.normals("target") if rcfg.method != "kiss" else None)
        coarse = [_icp_step(src_pc, tgt_pc, pose, rcfg.distance * level.voxel, level.voxel, rcfg.method,
                            rcfg.max_iterations, True, convergence=rcfg.convergence)[0]
                  for pose in coarse if time.perf_counter() < t_end]
    _add_time(timings, "refine", t0)
    ranked = sorted(range(len(coarse)), key=lambda i: -agreement(coarse[i]))[:rc.refined]
    before = agreement(np.asarray(result.transformation))
    best: tuple[int, tuple[FloatArray, float, float, int, FloatArray], dict[str, Any]] | None = None
    done, slowest = 0, 0.0
    for i in ranked:
        # not started with less time left than the slowest so far took: it would end past it
        if time.perf_counter() + slowest >= t_end:
            break
        t0 = time.perf_counter()
        icp: dict[str, Any] = {}
        refined = _refine(level, fine, coarse[i], rcfg, icp, None)
        slowest = max(slowest, time.perf_counter() - t0)
        _add_time(timings, "refine", t0)
        done += 1
        n = agreement(refined[0])
        if best is None or n > best[0]:
            best = (n, refined, icp)
    cut = len(coarse) < len(poses) or done < len(ranked)
    if best is None or best[0] <= before:
        return unchanged(poses=len(poses), refined=done, agreement=None if best is None else best[0],
                         previous_agreement=before, cut_by_deadline=cut)
    diag["recovery"] = {"poses": len(poses), "refined": done, "agreement": best[0],
                        "previous_agreement": before, "replaced": True, "cut_by_deadline": cut}
    t_ref, fit, rmse, _, info = best[1]
    n_inl = int(_agreeing(src_d, tgt_d, corr, t_ref, rcfg.distance * level.voxel).sum())
    # the checks and the rival in diag are the replaced estimate's; its scale and ICP are this one's
    diag["scale_voxel_size"] = level.voxel
    diag.pop("icp", None)
    diag.update(best[2])
    why = diag.get("failure", "no estimate validated")
    diag["failure"] = f"{why}; returned: the recovery search's pose, not validated"
    return _result(t_ref, fit, rmse, len(corr), n_inl, False, info, {}, diag)


def _estimate(src_d: FloatArray, tgt_d: FloatArray, corr: Correspondences, voxel: float, cfg: RegistrationConfig, *,
              sampler: str | None = None, max_iterations: int | None = None) -> RansacResult:
    """The global estimate from ``corr`` at the scale of ``voxel``, with ``cfg``'s global settings
    (``sampler`` and ``max_iterations`` in place of its own when given)."""
    from .global_registration import estimate_global_transform

    gcfg = cfg.global_
    its = gcfg.max_iterations if max_iterations is None else max_iterations
    return estimate_global_transform(src_d, tgt_d, corr, gcfg.threshold * voxel,
                                     sampler=gcfg.sampler if sampler is None else sampler,
                                     edge_length_ratio=gcfg.edge_length_ratio, confidence=gcfg.confidence,
                                     max_iterations=its, time_budget=gcfg.time_budget, graph_size=gcfg.graph_size,
                                     uniform_iterations=min(gcfg.uniform_iterations, its), seed=cfg.seed)


def _agreeing(src_d: FloatArray, tgt_d: FloatArray, corr: Correspondences, t: FloatArray,
              dist: float) -> NDArray[np.bool_]:
    """Which correspondences ``t`` maps within ``dist`` of their target point."""
    moved = src_d[corr.source_idx] @ t[:3, :3].T + t[:3, 3]
    close: NDArray[np.bool_] = np.linalg.norm(moved - tgt_d[corr.target_idx], axis=1) <= dist
    return close


def _rival(src_d: FloatArray, tgt_d: FloatArray, corr: Correspondences, t_glob: FloatArray,
           explained: NDArray[np.bool_], glob: RansacResult, voxel: float,
           cfg: RegistrationConfig) -> dict[str, Any] | None:
    """The best pose among the correspondences the accepted pose does not explain (``explained``
    False) (the global estimate again, seeded alike, for as many samples as the first took or
    1000, more for uniform samples: see below), compared with the accepted one by its raw
    agreement (``refine``: far enough away and agreeing enough to be refined; ``strong``: at
    least ``max_rival_ratio`` of it; ``ambiguous`` False, the caller's verdict once it refined
    the rival); None when too few are left or none is found."""
    gcfg, val = cfg.global_, cfg.validation
    assert val.max_rival_ratio is not None
    rest = np.flatnonzero(~explained)
    gate = min(val.rival_refine_ratio, val.max_rival_ratio)  # a rival worth refining
    need = gate * glob.num_inliers
    if rest.size < max(need, 3):
        return None
    others = corr.subset(rest)
    budget = max(glob.num_iterations, 1000)
    sampler = gcfg.sampler
    if glob.sampler == "UniformSampler" and gcfg.sampler in ("auto", "uniform"):
        # The accepted pose came from uniform samples. A rival worth the name explains at least
        # that share (gate) of its inliers among fewer correspondences, so uniform samples find
        # it within 1 / gate^3 times the samples the accepted pose took (8x at 0.5), at the
        # same confidence: no compatibility graph is needed (10 of 20 ms on KITTI).
        sampler = "uniform"
        budget = max(math.ceil(glob.num_iterations / gate**3), 1000)
    try:
        found = _estimate(src_d, tgt_d, others, voxel, cfg, sampler=sampler, max_iterations=budget)
    except (NoConsensusError, InvalidInputError):
        return None
    t_rival = np.asarray(found.transformation)
    delta = np.linalg.inv(t_glob) @ t_rival
    rotation = _rotation_deg(delta[:3, :3])
    # how far the rival moves the source's matched points from where the accepted pose puts them
    pts = src_d[corr.source_idx]
    shift = float(np.median(np.linalg.norm((pts @ t_rival[:3, :3].T + t_rival[:3, 3])
                                           - (pts @ t_glob[:3, :3].T + t_glob[:3, 3]), axis=1)))
    ratio = found.num_inliers / max(glob.num_inliers, 1)
    apart = rotation > val.max_refine_rotation_deg or shift > val.rival_separation * voxel
    return {"inliers": int(found.num_inliers), "ratio": round(float(ratio), 4), "rotation_deg": round(rotation, 3),
            "shift": round(shift, 4), "ambiguous": False, "refine": bool(apart and ratio >= gate),
            "strong": bool(ratio >= val.max_rival_ratio),
            "transformation": t_rival}


def _constraint_ratio(source: FloatArray, fine: _Scale, t: FloatArray, dist: float) -> float:
    """How well the overlap pins the pose down: the smallest over the largest eigenvalue of the
    point-to-plane information ``sum(J^T J)``, ``J = [((q - c) x n) / L, n]``, over the fine
    target points ``q`` (normals ``n``) that the ``source`` points (N, 3), moved by ``t``, meet
    within ``dist``; ``c`` is their centroid and ``L`` their RMS distance from it, which puts
    rotation and translation on one scale. A plane or a corridor leaves a translation free, a
    sphere every rotation: their ratio is about 0. Returns 0 when nothing overlaps."""
    tgt = fine.points("target")
    moved = source @ t[:3, :3].T + t[:3, 3]
    d, idx = fine.target_tree().query(moved, distance_upper_bound=dist)
    hit = np.isfinite(d)
    if hit.sum() < 6:
        return 0.0
    q = tgt[idx[hit]]
    n = fine.normals("target")[idx[hit]]
    q = q - q.mean(axis=0)
    scale = math.sqrt(float((q * q).sum(axis=1).mean())) or 1.0
    j = np.hstack([np.cross(q, n) / scale, n])
    ev = np.linalg.eigvalsh(j.T @ j)
    return float(ev[0] / ev[-1]) if ev[-1] > 0 else 0.0


def _chance_inliers(src: FloatArray, tgt: FloatArray, t: FloatArray, dist: float, voxel: float,
                    seed: int | None, trials: int = 16) -> int:
    """How many of the correspondences ``src[k] <-> tgt[k]`` (K, 3) a wrong pose that keeps the
    scene's dominant plane aligned explains: the most, over ``trials`` poses made from ``t`` by
    turning the moved source about the plane's normal (30-330 degrees, about its centroid) and
    sliding it along the plane (10-40 voxels). Two unrelated LiDAR scans whose grounds are
    aligned agree on this many matches by chance."""
    from .fitting import fit_plane

    moved = src @ t[:3, :3].T + t[:3, 3]
    if moved.shape[0] < 4:
        return 0
    try:  # the normal alone is wanted: no local optimisation (5 of 7 ms on 8,000 KITTI matches)
        n = np.asarray(fit_plane(tgt, voxel, seed=seed, local_optimization=False).model[:3], dtype=np.float64)
    except (NoConsensusError, InvalidInputError):
        n = np.array([0.0, 0.0, 1.0])
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    centre = moved.mean(axis=0)
    rng = np.random.default_rng(seed)
    k = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    turns = np.empty((trials, 3, 3))
    shifts = np.empty((trials, 3))
    for i in range(trials):
        a = math.radians(rng.uniform(30.0, 330.0))
        turns[i] = np.eye(3) + math.sin(a) * k + (1.0 - math.cos(a)) * (k @ k)  # Rodrigues about n
        phi = rng.uniform(0.0, 2.0 * math.pi)
        shifts[i] = rng.uniform(10.0, 40.0) * voxel * (math.cos(phi) * u + math.sin(phi) * w)
    # every trial at once, by one matrix product: (K, trials, 3) moved points
    p = ((moved - centre) @ turns.transpose(2, 0, 1).reshape(3, -1)).reshape(-1, trials, 3)
    p += centre + shifts
    p -= tgt[:, None, :]
    return int((np.einsum("kti,kti->kt", p, p) <= dist * dist).sum(axis=0).max())


def _off_plane(points: FloatArray, voxel: float, seed: int | None) -> int:
    """How many of ``points`` (N, 3) lie off their dominant plane (farther than one voxel)."""
    from .fitting import fit_plane

    if points.shape[0] < 4:
        return int(points.shape[0])
    try:
        plane = fit_plane(points, voxel, seed=seed)
    except (NoConsensusError, InvalidInputError):
        return int(points.shape[0])
    return int(points.shape[0] - plane.num_inliers)


def _result(t: FloatArray, fit: float, rmse: float, n_corr: int, n_inl: int, ok: bool, info: FloatArray,
            timings: dict[str, float], diag: dict[str, Any]) -> RegistrationResult:
    t = np.array(t, dtype=np.float64)
    t.flags.writeable = False
    info = np.array(info, dtype=np.float64)
    info.flags.writeable = False
    return RegistrationResult(t, float(fit), float(rmse), int(n_corr), int(n_inl), bool(ok), info, timings, diag)
