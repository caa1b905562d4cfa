"""Local shape descriptors: Fast Point Feature Histograms (FPFH, Rusu et al. 2009) via open3d.

An FPFH row is three 11-bin histograms of the angles between a point's normal and its
neighbours' normals: the point's own histogram plus its neighbours' weighted by inverse
distance, so in open3d's normalisation each 11-bin block sums to 200 (100 + 100). It depends
only on the relative geometry of points and normals, so it is invariant to rigid motion: the
features of a scan and of the same scan moved anywhere match, which is what lets registration
start from any pose. It does depend on the sign of the normals: orient them consistently (e.g.
towards the sensor, see :func:`registration.preprocess.estimate_normals`).

One caveat, from FPFH's definition (open3d's legacy and tensor code alike): a pair's third
angle is ``n1 . d`` or ``-n2 . d`` depending on which of ``|n1 . d|`` and ``|n2 . d|`` is larger,
so for two points with equal normals (common: neighbours whose normals came from the same
neighbourhood) the sign is a tie that rounding breaks, and moving the cloud can flip it. On a
12,000-point test scene moved rigidly, 51 of 1.7 million pairs flipped, changing the third
histogram of about 20 % of the rows by at most 3.7 (L2, of a row norm near 200); 99.7 % of
the moved rows still had their own original row as nearest neighbour.

Timings that chose the implementation (2 cores, open3d 0.20; normals radius 3 voxels, FPFH
radius 5 voxels, max_nn 100; three runs):

===============================================  ======================  ======================
cloud                                            legacy ``Feature.data``  tensor API (N, 33)
===============================================  ======================  ======================
KITTI 00 frame 0, 0.3 m voxels (20,397 points)   0.84-0.90 s              0.38-0.50 s
3DMatch redkitchen cloud_bin_0, 5 cm (5,182)     0.22-0.30 s              0.17-0.22 s
===============================================  ======================  ======================

:func:`compute_fpfh` uses the tensor API. The two agree to 1e-5 on the 3DMatch cloud; on the
KITTI cloud 220 of 20,397 rows differ (by up to 7.7 in one bin; a row sums to 600), also with
max_nn far above the largest neighbourhood, so not from truncation; the cause was not traced.
Both repeat bit for bit: each row depends only on fixed neighbourhoods, so open3d's threads do
not change the result.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .checks import integer_at_least, positive_number
from .errors import InvalidInputError
from .robust.models import validate_points

__all__ = ["FPFH_DIM", "compute_fpfh", "valid_feature_mask"]

log = logging.getLogger(__name__)

FPFH_DIM = 33

# Normals from open3d are unit to ~1e-7; anything further off is not a normal.
_UNIT_TOLERANCE = 1e-3


def compute_fpfh(points: Any, normals: Any, radius: float, max_nn: int = 100,
                 indices: Any = None) -> NDArray[np.float32]:
    """FPFH descriptors of (N, 3) ``points`` with their (N, 3) unit ``normals`` (same frame).

    ``indices`` (K,), if given, selects the keypoints to describe: the result is then (K, 33)
    in that order, each computed from its neighbours among all N points.

    Neighbours are at most ``max_nn`` nearest points within ``radius`` (about 5 voxel sizes;
    normals should come from a smaller radius, e.g. 2-3 voxels). Returns (N, 33) float32, row
    ``i`` describing point ``i``. A point with no neighbour within ``radius`` gets an all-zero
    row; it is returned as is (find such rows with :func:`valid_feature_mask`, and drop them
    before matching if they matter: all-zero rows match each other perfectly). The count is
    logged at DEBUG.

    Raises :class:`InvalidInputError` for empty, non-finite or mis-shaped input, normals whose
    shape differs from the points' or that are not unit vectors, a non-positive or non-finite
    ``radius``, or ``max_nn < 1``.
    """
    import open3d as o3d

    pts = validate_points(points, (3,), "points")
    nrm = validate_points(normals, (3,), "normals")
    if pts.shape[0] == 0:
        msg = "points is empty (0 rows); need at least 1 point"
        raise InvalidInputError(msg)
    if nrm.shape != pts.shape:
        msg = f"normals must match points: got normals {nrm.shape} for points {pts.shape}"
        raise InvalidInputError(msg)
    length = np.linalg.norm(nrm, axis=1)
    off = np.abs(length - 1.0) > _UNIT_TOLERANCE
    if off.any():
        first = int(np.flatnonzero(off)[0])
        msg = (f"normals must be unit vectors: {int(off.sum())} rows are not "
               f"(first at row {first}, length {length[first]:.6g})")
        raise InvalidInputError(msg)
    rad = positive_number(radius, "radius")
    max_nn = integer_at_least(max_nn, "max_nn")

    # (open3d's stubs have no overload for an array alone)
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))  # type: ignore[call-overload]
    cloud.point.normals = o3d.core.Tensor(nrm)  # type: ignore[call-overload]
    if indices is None:
        feats = o3d.t.pipelines.registration.compute_fpfh_feature(cloud, max_nn=int(max_nn), radius=rad)
    else:
        idx = np.asarray(indices)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 \
                or idx.max() >= pts.shape[0]:
            msg = f"indices must be a non-empty 1-D array of integers in [0, {pts.shape[0]})"
            raise InvalidInputError(msg)
        feats = o3d.t.pipelines.registration.compute_fpfh_feature(
            cloud, max_nn=int(max_nn), radius=rad, indices=o3d.core.Tensor(idx.astype(np.int64)))  # type: ignore[call-overload]
    out = np.ascontiguousarray(feats.numpy(), dtype=np.float32)
    if log.isEnabledFor(logging.DEBUG):
        log.debug("compute_fpfh: %d points, %d without neighbours (all-zero rows)",
                  out.shape[0], int((~out.any(axis=1)).sum()))
    return out


def valid_feature_mask(features: Any) -> NDArray[np.bool_]:
    """(N,) mask of the rows of (N, D) ``features`` that are not all zero.

    An all-zero FPFH row belongs to a point without neighbours within the feature radius: it
    says nothing about shape, and all such rows are at distance 0 from each other.
    """
    arr = np.asarray(features)
    if arr.ndim != 2:
        msg = f"features must have shape (N, D), got {arr.shape}"
        raise InvalidInputError(msg)
    return np.asarray(arr.any(axis=1), dtype=bool)
