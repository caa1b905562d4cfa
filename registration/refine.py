"""Refinement: ICP from a global estimate, coarse to fine.

* ``point_to_plane`` (default) and ``gicp`` (generalized ICP) through Open3D, with a robust
  Tukey kernel;
* ``kiss``: KISS-ICP's voxel-hash-map registration (``kiss_icp.registration``), which only
  returns a pose; fitness and RMSE are then measured here the same way.

Each level of the schedule downsamples both clouds at its voxel size and matches within
``max_correspondence_distance`` scaled to that level.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError
from .poses import rigid_pose
from .robust.models import validate_points

__all__ = ["IcpResult", "icp", "evaluate_alignment", "convergence_criteria"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IcpMethod = Literal["point_to_plane", "gicp", "kiss"]


@dataclass(frozen=True, slots=True)
class IcpResult:
    """``transformation`` (4x4 ``T_target_source``) and Open3D's measures of the final fit:
    ``fitness`` (share of source points with a target point within the distance),
    ``inlier_rmse``, ``num_correspondences``, ``information`` (6x6), iterations per level (known
    when ICP ran one iteration at a time, i.e. with ``on_iteration``; else None)."""

    transformation: FloatArray
    fitness: float
    inlier_rmse: float
    num_correspondences: int
    information: FloatArray
    iterations: tuple[int | None, ...]  # None where not known (no on_iteration, or KISS-ICP)
    history: tuple[tuple[float, float], ...]  # (fitness, inlier_rmse) after each level


def _cloud(points: FloatArray, normals: FloatArray | None = None) -> Any:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(normals)
    return pc


def evaluate_alignment(source: Any, target: Any, transformation: FloatArray,
                       max_correspondence_distance: float, *,
                       target_tree: Any = None) -> tuple[float, float, int, FloatArray]:
    """(fitness, inlier_rmse, correspondences, 6x6 information) of a pose on two clouds, as
    Open3D's ``evaluate_registration`` and ``get_information_matrix_from_point_clouds`` give
    them: each moved source point's nearest target point within the distance is its
    correspondence; the information sums, over those target points ``(x, y, z)``, ``G^T G`` with
    ``G = [[0, z, -y, 1, 0, 0], [-z, 0, x, 0, 1, 0], [y, -x, 0, 0, 0, 1]]``. One k-d tree
    (scipy's; ``target_tree``, a ``cKDTree`` of ``target``, when the caller has one) serves
    both, where Open3D builds one for each. ``source`` and ``target`` are (N, 3) arrays or Open3D
    point clouds."""
    from scipy.spatial import cKDTree

    src = np.asarray(source.points) if not isinstance(source, np.ndarray) else source
    tgt = np.asarray(target.points) if not isinstance(target, np.ndarray) else target
    t = np.asarray(transformation, dtype=np.float64)
    if src.shape[0] == 0 or tgt.shape[0] == 0:
        return 0.0, 0.0, 0, np.zeros((6, 6))
    tree = target_tree if target_tree is not None else cKDTree(tgt)
    d, idx = tree.query(src @ t[:3, :3].T + t[:3, 3], distance_upper_bound=max_correspondence_distance)
    hit = d <= max_correspondence_distance
    n = int(hit.sum())
    if n == 0:
        return 0.0, 0.0, 0, np.zeros((6, 6))
    q = tgt[idx[hit]]
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    zero, one = np.zeros(n), np.ones(n)
    g = np.stack([np.stack([zero, z, -y, one, zero, zero], axis=1),
                  np.stack([-z, zero, x, zero, one, zero], axis=1),
                  np.stack([y, -x, zero, zero, zero, one], axis=1)]).reshape(-1, 6)
    info = g.T @ g
    return n / src.shape[0], float(math.sqrt(float((d[hit] ** 2).mean()))), n, info


def _check_pose(init: Any) -> FloatArray:
    return np.eye(4) if init is None else rigid_pose(init, "init")


def convergence_criteria(dist: float, convergence: float, max_iterations: int) -> Any:
    """Open3D's ``ICPConvergenceCriteria`` for scanreg's stopping rule: an iteration that changes
    the fitness by less than ``convergence`` and the inlier RMSE by less than ``convergence``
    times the correspondence distance ``dist`` ends ICP (Open3D tests absolute changes)."""
    import open3d as o3d

    return o3d.pipelines.registration.ICPConvergenceCriteria(
        relative_fitness=convergence, relative_rmse=convergence * dist, max_iteration=max_iterations)


def _icp_step(s_pc: Any, t_pc: Any, t: FloatArray, dist: float, voxel: float, method: str,
              max_iterations: int, robust_kernel: bool,
              on_iteration: Callable[[int, FloatArray, float, float], None] | None = None, *,
              convergence: float = 1e-4) -> tuple[FloatArray, int | None]:
    """ICP at one level: the pose, and the iterations it took (None where they are not known:
    Open3D's one-call path and KISS-ICP do not report them)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if method == "kiss":
        return _kiss_align(np.asarray(s_pc.points), np.asarray(t_pc.points), t, voxel, dist), None
    criteria = convergence_criteria(dist, convergence, max_iterations)
    d_fit, d_rmse = criteria.relative_fitness, criteria.relative_rmse  # the one-step path's test
    loss = reg.TukeyLoss(k=dist) if robust_kernel else reg.L2Loss()
    # point-to-plane uses the target's normals only; GICP the covariances of both
    for pc in ((s_pc, t_pc) if method == "gicp" else (t_pc,)):
        if not pc.has_normals():
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    if method == "gicp":
        def run(t0: FloatArray, crit: Any) -> Any:
            return reg.registration_generalized_icp(s_pc, t_pc, dist, t0,
                                                    reg.TransformationEstimationForGeneralizedICP(loss), crit)
    elif method == "point_to_plane":
        def run(t0: FloatArray, crit: Any) -> Any:
            return reg.registration_icp(s_pc, t_pc, dist, t0, reg.TransformationEstimationPointToPlane(loss), crit)
    else:
        msg = f"unknown ICP method {method!r}; choose point_to_plane, gicp or kiss"
        raise InvalidInputError(msg)
    if on_iteration is None:
        res = run(t, criteria)
        return np.asarray(res.transformation, dtype=np.float64), None
    # one iteration at a time, with open3d's convergence test (absolute changes of fitness and
    # RMSE) between them, so that each step can be reported
    one = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=1)
    prev: tuple[float, float] | None = None
    i = 0
    for i in range(max_iterations):
        res = run(t, one)
        t = np.asarray(res.transformation, dtype=np.float64)
        on_iteration(i, t, float(res.fitness), float(res.inlier_rmse))
        if prev is not None and abs(prev[0] - res.fitness) < d_fit and abs(prev[1] - res.inlier_rmse) < d_rmse:
            break
        prev = (float(res.fitness), float(res.inlier_rmse))
    return t, i + 1


def icp(
    source_points: Any,
    target_points: Any,
    init: Any = None,
    *,
    voxel_sizes: tuple[float, ...],
    max_correspondence_distance: float,
    method: IcpMethod = "point_to_plane",
    max_iterations: int = 30,
    robust_kernel: bool = True,
    convergence: float = 1e-4,
    source_normals: Any = None,
    target_normals: Any = None,
    on_iteration: Callable[[int, FloatArray, float, float], None] | None = None,
) -> IcpResult:
    """Refine ``init`` (4x4 ``T_target_source``, identity if None) by ICP, coarse to fine.

    ``voxel_sizes`` is the schedule (largest first); at level ``k`` the clouds are downsampled
    at ``voxel_sizes[k]`` and the correspondence distance is
    ``max_correspondence_distance * voxel_sizes[k] / finest``, ``finest`` the smallest non-zero
    size. A level of size 0 matches within ``max_correspondence_distance`` on the clouds as
    given, with ``source_normals``/``target_normals`` (N, 3) when supplied (the pipeline passes
    the clouds and normals its features were computed on, so nothing is computed twice). The final measures are taken at the last level. ``on_iteration``, if
    given, is called after every iteration with (iteration, T_target_source, fitness,
    inlier_rmse); ICP then runs one open3d iteration at a time (the same steps; the KISS-ICP
    method reports its final pose only). A level ends after ``max_iterations``, or once an
    iteration changes the fitness by less than ``convergence`` and the inlier RMSE by less than
    ``convergence`` times the level's correspondence distance.
    """
    src = validate_points(source_points, (3,), "source_points")
    tgt = validate_points(target_points, (3,), "target_points")
    t = _check_pose(init)
    if not voxel_sizes or any(not math.isfinite(v) or v < 0 for v in voxel_sizes):
        msg = f"voxel_sizes must be non-negative, got {voxel_sizes}"
        raise InvalidInputError(msg)
    if not math.isfinite(max_correspondence_distance) or max_correspondence_distance <= 0:
        msg = f"max_correspondence_distance must be positive, got {max_correspondence_distance}"
        raise InvalidInputError(msg)
    if not 0.0 < convergence < 1.0:
        msg = f"convergence must be in (0, 1), got {convergence}"
        raise InvalidInputError(msg)
    finest = min((v for v in voxel_sizes if v > 0), default=1.0)  # the reference of the distances
    iterations: list[int | None] = []
    history: list[tuple[float, float]] = []
    s_pc = t_pc = None
    for v in voxel_sizes:
        dist = max_correspondence_distance * (v or finest) / finest
        if v == 0:
            s_pc = _cloud(src, None if source_normals is None else validate_points(source_normals, (3,), "normals"))
            t_pc = _cloud(tgt, None if target_normals is None else validate_points(target_normals, (3,), "normals"))
        else:
            s_pc = _cloud(src).voxel_down_sample(v)
            t_pc = _cloud(tgt).voxel_down_sample(v)
        if len(s_pc.points) < 3 or len(t_pc.points) < 3:
            msg = f"ICP at voxel {v}: only {len(s_pc.points)} source / {len(t_pc.points)} target points left"
            raise InvalidInputError(msg)
        t, its = _icp_step(s_pc, t_pc, t, dist, v or dist / 2.0, method, max_iterations, robust_kernel, on_iteration,
                           convergence=convergence)
        iterations.append(its)
        if len(voxel_sizes) > 1:
            fit, rmse, _, _ = evaluate_alignment(s_pc, t_pc, t, dist)
            history.append((fit, rmse))
            log.debug("ICP level voxel %.4g: fitness %.3f rmse %.4g", v, fit, rmse)
    fitness, rmse, ncorr, info = evaluate_alignment(s_pc, t_pc, t, max_correspondence_distance)
    if not history:
        history.append((fitness, rmse))
    t.flags.writeable = False
    info.flags.writeable = False
    return IcpResult(t, fitness, rmse, ncorr, info, tuple(iterations), tuple(history))


def _kiss_align(src: FloatArray, tgt: FloatArray, init: FloatArray, voxel: float, dist: float) -> FloatArray:
    from kiss_icp.config import load_config
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    cfg = load_config(None)
    vmap = VoxelHashMap(voxel_size=voxel, max_distance=1e9, max_points_per_voxel=cfg.mapping.max_points_per_voxel)
    vmap.add_points(tgt)
    # positional: kiss-icp 1.0 names the first parameter max_num_iteration, 1.3 max_num_iterations
    reg = Registration(cfg.registration.max_num_iterations, cfg.registration.convergence_criterion,
                       cfg.registration.max_num_threads)
    # Sophus aborts the process on a rotation orthogonal to less than about 1e-10 (the pose of a
    # text file is 1e-7 off): it gets the nearest rotation
    guess = rigid_pose(init, "init")
    pose = reg.align_points_to_map(points=src, voxel_map=vmap, initial_guess=guess,
                                   max_correspondance_distance=dist, kernel=dist / 3.0)
    return np.asarray(pose, dtype=np.float64)
