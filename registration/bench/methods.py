"""The methods a benchmark compares, as an explicit registry (:data:`METHODS`).

Registration methods (suites ``real`` and ``synthetic``), each given the displaced source and
the target as (N, 3) float64 arrays, timed from there (features included):

* ``scanreg``: :func:`registration.register` with ``RegistrationConfig(seed=...)``;
* ``open3d-ransac``: Open3D's own pipeline at the voxel size scanreg chooses
  (:func:`registration.pipeline.choose_voxel_size`): ``voxel_down_sample``, normals and FPFH
  with the radii and neighbour counts of scanreg's ``FeatureConfig``,
  ``registration_ransac_based_on_feature_matching`` (mutual filter, edge-length and distance
  checkers, scanreg's ``GlobalConfig`` threshold, iterations and confidence), then
  point-to-plane ICP at the voxel size (scanreg's ``RefineConfig`` distance, iterations and stopping rule,
  Tukey kernel) in Open3D calls;
* ``open3d-fgr``: the same FPFH, ``registration_fgr_based_on_feature_matching`` (Open3D's
  tutorial setting: maximum correspondence distance half a voxel), then the same ICP;
* ``kiss-matcher``: ``KISSMatcher(KISSMatcherConfig(voxel)).estimate`` in a worker process
  (:mod:`registration.bench.kiss_worker`), the voxel raised to the smallest KISS-Matcher
  accepts where scanreg's is below it; ``kiss-matcher+icp``: its estimate refined by
  :func:`registration.refine.icp` at the voxel size (one level), with scanreg's distance,
  iterations and stopping rule;
* ``scanreg-global`` / ``open3d-global`` (analysis): the global stage alone on the SAME
  correspondences, those :func:`register` matches at its finest scale (the voxel size; it
  tries a coarser one first), computed untimed with scanreg's stage functions; then scanreg's
  :func:`registration.global_registration.estimate_global_transform` and Open3D's
  ``registration_ransac_based_on_correspondence`` (edge-length and distance checkers) are
  timed on them. Their errors are those of the global estimate, unrefined. They run when
  scanreg and an Open3D method are both selected, or when named.

Engine methods (suite ``engine``): ``scanreg``, ``open3d-ransac`` (``segment_plane``,
``registration_ransac_based_on_correspondence``) and ``sklearn-ransac`` (``RANSACRegressor``,
planes only); see :mod:`registration.bench.engine`.

A method whose modules cannot be imported is skipped with a note. Anything a method raises is
a failed run, reported with its message.
"""

from __future__ import annotations

import importlib
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError
from ..pipeline import RegistrationConfig
from . import engine
from .results import Estimate
from .suites import PairCase

if TYPE_CHECKING:
    from ..matching import Correspondences
    from .kiss_worker import KissMatcherProcess

__all__ = ["Method", "METHODS", "Selection", "select_methods", "CaseContext"]

FloatArray = NDArray[np.float64]
PairRunner = Callable[[PairCase, "CaseContext"], Estimate]
PlaneRunner = Callable[[engine.PlaneCase], Estimate]
RigidRunner = Callable[[engine.RigidCase], Estimate]

# Open3D's FGR as its tutorial runs it: maximum correspondence distance 0.5 voxel.
FGR_DISTANCE = 0.5
ICP_NORMAL_RADIUS = 2.5  # voxels, as registration.refine estimates ICP normals
ICP_NORMAL_MAX_NN = 30


@dataclass(frozen=True)
class Method:
    """A method of the registry: ``requires`` names the modules it imports (it is skipped when
    one fails); ``run_pair`` runs it on a registration case, ``run_plane`` / ``run_rigid`` on
    the engine's problems (None where it does not apply). ``analysis`` methods are added when
    scanreg and an Open3D method are both selected."""

    name: str
    summary: str
    requires: tuple[str, ...] = ()
    run_pair: PairRunner | None = None
    run_plane: PlaneRunner | None = None
    run_rigid: RigidRunner | None = None
    analysis: bool = False

    @property
    def suites(self) -> tuple[str, ...]:
        pair = ("real", "synthetic") if self.run_pair is not None else ()
        return (*pair, *(("engine",) if self.run_plane or self.run_rigid else ()))

    def unavailable(self) -> str | None:
        """Why the method cannot run here (an import that fails), None when it can."""
        for module in self.requires:
            try:
                importlib.import_module(module)
            except Exception as exc:  # noqa: BLE001 - ImportError, or OSError of a missing shared library
                return f"`import {module}` failed ({type(exc).__name__}: {exc})"
        return None


# The shared inputs of a case ---------------------------------------------------------------


@dataclass(frozen=True)
class SharedCorrespondences:
    """scanreg's downsampled clouds at one scale and the correspondences its matching keeps."""

    source: FloatArray
    target: FloatArray
    correspondences: Correspondences
    voxel: float


@dataclass(frozen=True)
class RerunSink:
    """Where scanreg's runs are recorded: one ``.rrd`` per run in ``folder`` (kept only for the
    runs outside the pair's tolerance when ``failures_only``), or streamed to ``connect``."""

    folder: Path | None = None
    connect: str | None = None
    failures_only: bool = False

    def open(self, case: PairCase) -> tuple[Any, Path | None]:
        from ..visualize import rerun_visualizer

        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{case.suite}_{case.pair}_trial{case.trial}")
            path = self.folder / f"{stem}.rrd"
            return rerun_visualizer(save=path, seed=case.seed), path
        return rerun_visualizer(connect=self.connect, seed=case.seed, check=False), None  # checked once


class CaseContext:
    """What the methods of one case share, computed once and outside any method's timing: the
    voxel size, scanreg's correspondences for the global-only methods, KISS-Matcher's estimate
    for its refined variant."""

    def __init__(self, case: PairCase, kiss: KissMatcherProcess | None = None,
                 rerun: RerunSink | None = None) -> None:
        self.case = case
        self.rerun = rerun
        self.config = RegistrationConfig(seed=case.seed)
        self._kiss_process = kiss
        self._voxel: float | None = None
        self._shared: SharedCorrespondences | BaseException | None = None
        self._kiss: Estimate | BaseException | None = None

    def voxel(self) -> float:
        """The voxel size :func:`register` chooses for this case."""
        from ..pipeline import choose_voxel_size

        if self._voxel is None:
            self._voxel = choose_voxel_size(
                self.case.source, self.case.target, points_wanted=self.config.voxel_points
            )
        return self._voxel

    def correspondences(self) -> SharedCorrespondences:
        """The global stage's input as :func:`register` builds it at its finest scale."""
        if self._shared is None:
            try:
                self._shared = _scanreg_correspondences(self.case, self.config, self.voxel())
            except Exception as exc:  # noqa: BLE001 - every method that needs it fails with it
                self._shared = exc
        if isinstance(self._shared, BaseException):
            why = f"{type(self._shared).__name__}: {self._shared}"
            msg = f"scanreg's stage functions gave no correspondences: {why}"
            raise RuntimeError(msg) from self._shared  # (a Ctrl-C turned into it is found through the cause)
        return self._shared

    def kiss(self) -> Estimate:
        """KISS-Matcher's estimate of this case (run once for both KISS-Matcher methods)."""
        if self._kiss is None:
            try:
                self._kiss = _kiss_estimate(self.case, self)
            except Exception as exc:  # noqa: BLE001 - re-raised for every method that needs it
                self._kiss = exc
        if isinstance(self._kiss, BaseException):
            raise self._kiss
        return self._kiss

    def kiss_process(self) -> KissMatcherProcess:
        if self._kiss_process is None:
            msg = "no KISS-Matcher worker was given to this case"
            raise RuntimeError(msg)
        return self._kiss_process


def _scanreg_correspondences(case: PairCase, cfg: RegistrationConfig, voxel: float) -> SharedCorrespondences:
    # The steps of registration.pipeline._attempt at its finest scale, in public calls, on the clouds
    # as given (register centres them first: its voxel grid, so its matches, differ a little). (Its first,
    # coarser scale would judge an unrefined estimate on clouds of 2.5 voxels against tolerances
    # of a voxel or so.)
    from ..features import compute_fpfh
    from ..pipeline import match_scan_features
    from ..preprocess import drop_nonfinite, estimate_normals, voxel_downsample

    f = cfg.features
    v = voxel * min(cfg.scales)
    clouds, feats = [], []
    for pts in (case.source, case.target):
        d = voxel_downsample(drop_nonfinite(np.asarray(pts, dtype=np.float64))[0], v)
        normals = estimate_normals(d, f.normal_radius * v, f.normal_max_nn, orient_towards=d.mean(axis=0))
        clouds.append(d)
        feats.append(compute_fpfh(d, normals, f.fpfh_radius * v, f.fpfh_max_nn))
    matched = match_scan_features(feats[0], feats[1], cfg.matching, cfg.global_.max_correspondences)
    if matched.correspondences is None:
        msg = f"{matched.valid_features[0]} source / {matched.valid_features[1]} target points have any neighbours"
        raise InvalidInputError(msg)
    return SharedCorrespondences(clouds[0], clouds[1], matched.correspondences, v)


def _explained(shared: SharedCorrespondences, t: FloatArray, threshold: float) -> int:
    """Correspondences that ``t`` maps within ``threshold``: one count for both global stages."""
    c = shared.correspondences
    moved = shared.source[c.source_idx] @ t[:3, :3].T + t[:3, 3]
    return int(np.count_nonzero(np.linalg.norm(moved - shared.target[c.target_idx], axis=1) <= threshold))


# Registration methods ------------------------------------------------------------------------


def run_scanreg(case: PairCase, ctx: CaseContext) -> Estimate:
    from ..pipeline import register

    vis, path = ctx.rerun.open(case) if ctx.rerun is not None else (None, None)
    t0 = time.perf_counter()
    try:
        res = register(case.source, case.target, ctx.config, visualizer=vis)
    finally:
        if vis is not None:
            vis.close()
    wall = time.perf_counter() - t0
    if path is not None and ctx.rerun is not None and ctx.rerun.failures_only:
        re_deg, te = case.errors(np.asarray(res.transformation))
        if re_deg < case.rot_tol_deg and te < case.trans_tol:
            path.unlink(missing_ok=True)
    stages = {k: float(v) for k, v in res.timings.items() if k != "total"}
    stages["total"] = wall
    notes = () if res.success else (str(res.diagnostics.get("failure", "success=False")),)
    extra = {
        "voxel_size": float(res.diagnostics["voxel_size"]),
        "scale_voxel_size": res.diagnostics.get("scale_voxel_size"),
        "num_correspondences": res.num_correspondences,
        "num_inliers": res.num_inliers,
        "fitness": res.fitness,
    }
    return Estimate(np.asarray(res.transformation, dtype=np.float64), stages, res.success, notes, extra)


def run_scanreg_rerun(case: PairCase, ctx: CaseContext) -> Estimate:
    """``register()`` with every stage logged to a rerun recording (a temporary file): its
    time against scanreg's is the cost of the logging."""
    import tempfile

    from ..pipeline import register
    from ..visualize import rerun_visualizer

    with tempfile.TemporaryDirectory(prefix="scanreg-rerun-") as tmp:
        path = Path(tmp) / "run.rrd"
        t0 = time.perf_counter()
        vis = rerun_visualizer(save=path, seed=case.seed)
        try:
            res = register(case.source, case.target, ctx.config, visualizer=vis)
        finally:
            vis.close()
        wall = time.perf_counter() - t0
        size = path.stat().st_size
    stages = {k: float(v) for k, v in res.timings.items() if k != "total"}
    stages["total"] = wall
    notes = (f"recording {size / 1e6:.1f} MB",)
    return Estimate(np.asarray(res.transformation, dtype=np.float64), stages, res.success, notes,
                    {"voxel_size": float(res.diagnostics["voxel_size"]), "recording_bytes": size})


def _o3d_cloud(points: FloatArray) -> Any:
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def _open3d_features(
    case: PairCase, cfg: RegistrationConfig, voxel: float, timings: dict[str, float]
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Full clouds, downsampled clouds and their FPFH, Open3D's way (timed into ``timings``)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    f = cfg.features
    t0 = time.perf_counter()
    src_full, tgt_full = _o3d_cloud(case.source), _o3d_cloud(case.target)
    src, tgt = src_full.voxel_down_sample(voxel), tgt_full.voxel_down_sample(voxel)
    timings["preprocess"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    feats = []
    for pc in (src, tgt):
        pc.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=f.normal_radius * voxel, max_nn=f.normal_max_nn)
        )
        feats.append(
            reg.compute_fpfh_feature(  # type: ignore[call-arg]  # the stub omits indices' default
                pc, o3d.geometry.KDTreeSearchParamHybrid(radius=f.fpfh_radius * voxel, max_nn=f.fpfh_max_nn)
            )
        )
    timings["features"] = time.perf_counter() - t0
    return src_full, tgt_full, src, tgt, feats[0], feats[1]


def _open3d_icp(
    source: Any,
    target: Any,
    init: FloatArray,
    cfg: RegistrationConfig,
    voxel: float,
    timings: dict[str, float],
) -> tuple[FloatArray, float]:
    """Point-to-plane ICP at ``voxel`` in Open3D calls (scanreg's distance, iterations and stopping rule)."""
    import open3d as o3d

    from ..refine import convergence_criteria

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    dist = cfg.refine.distance * voxel
    s, g = source.voxel_down_sample(voxel), target.voxel_down_sample(voxel)
    for pc in (s, g):
        pc.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=ICP_NORMAL_RADIUS * voxel, max_nn=ICP_NORMAL_MAX_NN)
        )
    res = reg.registration_icp(
        s,
        g,
        dist,
        np.array(init, dtype=np.float64),
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist)),
        convergence_criteria(dist, cfg.refine.convergence, cfg.refine.max_iterations),  # scanreg's stopping rule too
    )
    timings["refine"] = time.perf_counter() - t0
    return np.asarray(res.transformation, dtype=np.float64), float(res.fitness)


def _open3d_ransac_options(g: Any, thr: float) -> dict[str, Any]:
    """Open3D RANSAC's settings as the issue gives them, from scanreg's global section ``g``:
    edge-length and distance checkers, its iteration cap and confidence."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    return {
        "max_correspondence_distance": thr,
        "estimation_method": reg.TransformationEstimationPointToPoint(False),
        "ransac_n": 3,
        "checkers": [
            reg.CorrespondenceCheckerBasedOnEdgeLength(g.edge_length_ratio),
            reg.CorrespondenceCheckerBasedOnDistance(thr),
        ],
        "criteria": reg.RANSACConvergenceCriteria(g.max_iterations, g.confidence),
    }


def run_open3d_ransac(case: PairCase, ctx: CaseContext) -> Estimate:
    import open3d as o3d

    reg = o3d.pipelines.registration
    cfg, voxel = ctx.config, ctx.voxel()
    g = cfg.global_
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    src_full, tgt_full, src, tgt, fs, ft = _open3d_features(case, cfg, voxel, timings)
    thr = g.threshold * voxel
    o3d.utility.random.seed(case.seed)
    t0 = time.perf_counter()
    glob = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        fs,
        ft,
        mutual_filter=True,
        **_open3d_ransac_options(g, thr),
    )
    timings["global"] = time.perf_counter() - t0  # includes its feature matching
    t, fitness = _open3d_icp(src_full, tgt_full, np.asarray(glob.transformation), cfg, voxel, timings)
    timings["total"] = time.perf_counter() - t_all
    note = (
        f"{len(src.points)}/{len(tgt.points)} points; RANSAC fitness {glob.fitness:.2f}, "
        f"ICP fitness {fitness:.2f}"
    )
    return Estimate(t, timings, None, (note,), {"voxel_size": voxel})


def run_open3d_fgr(case: PairCase, ctx: CaseContext) -> Estimate:
    import open3d as o3d

    reg = o3d.pipelines.registration
    cfg, voxel = ctx.config, ctx.voxel()
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    src_full, tgt_full, src, tgt, fs, ft = _open3d_features(case, cfg, voxel, timings)
    o3d.utility.random.seed(case.seed)
    t0 = time.perf_counter()
    glob = reg.registration_fgr_based_on_feature_matching(
        src,
        tgt,
        fs,
        ft,
        reg.FastGlobalRegistrationOption(maximum_correspondence_distance=FGR_DISTANCE * voxel),
    )
    timings["global"] = time.perf_counter() - t0  # includes its feature matching
    t, fitness = _open3d_icp(src_full, tgt_full, np.asarray(glob.transformation), cfg, voxel, timings)
    timings["total"] = time.perf_counter() - t_all
    note = f"FGR fitness {glob.fitness:.2f}, ICP fitness {fitness:.2f}"
    return Estimate(t, timings, None, (note,), {"voxel_size": voxel})


def _kiss_estimate(case: PairCase, ctx: CaseContext) -> Estimate:
    voxel = ctx.voxel()
    out = ctx.kiss_process().estimate(case.source, case.target, voxel)
    outside = max(0.0, out.timings["total"] - sum(v for k, v in out.timings.items() if k != "total"))
    notes = [
        f"{out.num_final_inliers} final inliers; {outside * 1e3:.0f} ms of its total outside its stage "
        "clocks (float32 copy, the binding's input conversion)"
    ]
    if out.voxel > voxel:
        notes.insert(0, f"voxel raised to its minimum {out.voxel:.4g} (scanreg's: {voxel:.4g})")
    return Estimate(
        out.transformation,
        dict(out.timings),
        out.valid,
        tuple(notes),
        {"voxel_size": out.voxel, "num_final_inliers": out.num_final_inliers},
    )


def run_kiss(case: PairCase, ctx: CaseContext) -> Estimate:
    return ctx.kiss()


def run_kiss_icp(case: PairCase, ctx: CaseContext) -> Estimate:
    from ..refine import icp

    try:
        kiss = ctx.kiss()
    except Exception as exc:  # noqa: BLE001 - whatever KISS-Matcher raised, this run fails with it
        msg = f"KISS-Matcher failed: {type(exc).__name__}: {exc}"
        raise RuntimeError(msg) from None
    cfg, voxel = ctx.config, ctx.voxel()
    method = cfg.refine.method if cfg.refine.method != "none" else "point_to_plane"
    t0 = time.perf_counter()
    res = icp(
        case.source,
        case.target,
        kiss.model,
        voxel_sizes=(voxel,),
        max_correspondence_distance=cfg.refine.distance * voxel,
        method=method,
        max_iterations=cfg.refine.max_iterations,
        convergence=cfg.refine.convergence,
    )
    s = time.perf_counter() - t0
    timings = {k: v for k, v in kiss.timings.items() if k != "total"}
    timings["refine"] = s
    timings["total"] = kiss.timings["total"] + s
    return Estimate(
        np.asarray(res.transformation, dtype=np.float64),
        timings,
        kiss.valid,
        (f"{method} ICP at scanreg's voxel {voxel:.4g}, fitness {res.fitness:.2f}",),
        {"voxel_size": voxel},
    )


def run_scanreg_global(case: PairCase, ctx: CaseContext) -> Estimate:
    from ..global_registration import estimate_global_transform

    shared = ctx.correspondences()
    g = ctx.config.global_
    thr = g.threshold * shared.voxel
    t0 = time.perf_counter()
    res = estimate_global_transform(
        shared.source,
        shared.target,
        shared.correspondences,
        thr,
        sampler=g.sampler,
        edge_length_ratio=g.edge_length_ratio,
        confidence=g.confidence,
        max_iterations=g.max_iterations,
        time_budget=g.time_budget,
        graph_size=g.graph_size,
        uniform_iterations=g.uniform_iterations,
        seed=case.seed,
    )
    s = time.perf_counter() - t0
    t = np.asarray(res.transformation, dtype=np.float64)
    n = len(shared.correspondences)
    note = (
        f"{_explained(shared, t, thr)}/{n} correspondences within the threshold; "
        f"{res.num_iterations:,} iterations, stop: {res.stop_reason.value}"
    )
    return Estimate(
        t,
        {"global": s, "total": s},
        None,
        (note,),
        {"voxel_size": shared.voxel, "num_correspondences": n, "iterations": res.num_iterations},
    )


def run_open3d_global(case: PairCase, ctx: CaseContext) -> Estimate:
    import open3d as o3d

    reg = o3d.pipelines.registration
    shared = ctx.correspondences()
    g = ctx.config.global_
    thr = g.threshold * shared.voxel
    c = shared.correspondences
    src, tgt = _o3d_cloud(shared.source), _o3d_cloud(shared.target)
    pairs = o3d.utility.Vector2iVector(
        np.ascontiguousarray(np.stack([c.source_idx, c.target_idx], 1), dtype=np.int32)
    )
    o3d.utility.random.seed(case.seed)
    t0 = time.perf_counter()
    res = reg.registration_ransac_based_on_correspondence(
        src,
        tgt,
        pairs,
        **_open3d_ransac_options(g, thr),
    )
    s = time.perf_counter() - t0
    t = np.asarray(res.transformation, dtype=np.float64)
    note = f"{_explained(shared, t, thr)}/{len(c)} correspondences within the threshold"
    return Estimate(
        t,
        {"global": s, "total": s},
        None,
        (note,),
        {"voxel_size": shared.voxel, "num_correspondences": len(c)},
    )


# The registry ------------------------------------------------------------------------------

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "scanreg",
            "scanreg: `register()` end to end; the engine's `fit_plane` and `estimate_rigid_transform`",
            (),
            run_scanreg,
            engine.scanreg_plane,
            engine.scanreg_rigid,
        ),
        Method(
            "scanreg+rerun",
            "scanreg's `register()` logging every stage to a rerun recording (the cost of logging)",
            ("rerun",),
            run_scanreg_rerun,
        ),
        Method(
            "open3d-ransac",
            "Open3D: FPFH, `registration_ransac_based_on_feature_matching`, point-to-plane ICP; "
            "the engine's `segment_plane` and `registration_ransac_based_on_correspondence`",
            ("open3d",),
            run_open3d_ransac,
            engine.open3d_plane,
            engine.open3d_rigid,
        ),
        Method(
            "open3d-fgr",
            "Open3D: FPFH, `registration_fgr_based_on_feature_matching`, point-to-plane ICP",
            ("open3d",),
            run_open3d_fgr,
        ),
        Method(
            "kiss-matcher",
            "KISS-Matcher `KISSMatcher.estimate` (its own Faster-PFH, graph pruning, solver)",
            ("kiss_matcher",),
            run_kiss,
        ),
        Method(
            "kiss-matcher+icp",
            "KISS-Matcher's estimate refined by scanreg's `refine.icp`",
            ("kiss_matcher",),
            run_kiss_icp,
        ),
        Method(
            "scanreg-global",
            "scanreg's global stage alone on scanreg's correspondences (unrefined)",
            (),
            run_scanreg_global,
            analysis=True,
        ),
        Method(
            "open3d-global",
            "Open3D's `registration_ransac_based_on_correspondence` on scanreg's correspondences (unrefined)",
            ("open3d",),
            run_open3d_global,
            analysis=True,
        ),
        Method(
            "sklearn-ransac",
            "scikit-learn `RANSACRegressor` (engine suite, planes only)",
            ("sklearn",),
            run_plane=engine.sklearn_plane,
        ),
    )
}


@dataclass(frozen=True)
class Selection:
    """The methods that run (registry order), those skipped and why, and the analysis methods
    added because scanreg and an Open3D method were both asked for."""

    methods: tuple[str, ...]
    skipped: dict[str, str]
    added: tuple[str, ...]


def select_methods(names: Sequence[str] | None) -> Selection:
    """``names`` (None: every method of the registry), less those that cannot be imported."""
    if names is None:
        wanted = list(METHODS)
        added: list[str] = []
    else:
        wanted = [n for n in METHODS if n in names]
        end_to_end = [n for n in wanted if not METHODS[n].analysis and METHODS[n].run_pair is not None]
        both = "scanreg" in wanted and any(n.startswith("open3d") for n in end_to_end)
        added = [n for n, m in METHODS.items() if both and m.analysis and n not in wanted]
        wanted = [n for n in METHODS if n in wanted or n in added]
    skipped: dict[str, str] = {}
    for n in wanted:
        why = METHODS[n].unavailable()
        if why is not None:
            skipped[n] = why
    return Selection(
        tuple(n for n in wanted if n not in skipped), skipped, tuple(n for n in added if n not in skipped)
    )
