"""Models the engine can estimate: the protocol and the built-in geometric models.

A model knows its minimal sample size, fits hypotheses from minimal samples (batched),
computes residuals, refits by least squares on inliers and tests samples for degeneracy.
Built-in models carry a ``kind`` understood by the compiled kernels, so the hypothesis loop
runs without Python work per hypothesis; a user model with ``kind = None`` runs through the
same loop on its numpy methods.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..errors import DegenerateDataError, InvalidInputError
from . import _kernels as K

__all__ = [
    "Model",
    "Line2D",
    "Line3D",
    "Plane",
    "Sphere",
    "RigidTransform",
    "validate_points",
]

FloatArray = NDArray[np.float64]


@runtime_checkable
class Model(Protocol):
    """What the engine needs of a model.

    ``fit_minimal`` takes ``samples`` (B, sample_size) row indices into ``data`` and returns
    ``params`` (B, num_params) and ``status`` (B,) int8 (``0`` ok, ``1`` degenerate sample,
    ``2`` rejected by a pre-test). A sample that yields several models is expressed by a model
    whose ``fit_minimal`` returns ``B * k`` rows; the engine only needs one row per hypothesis.
    """

    # read-only: the models give them as class variables
    @property
    def name(self) -> str: ...
    @property
    def sample_size(self) -> int: ...
    @property
    def num_params(self) -> int: ...
    @property
    def residual_dof(self) -> int: ...
    @property
    def kind(self) -> int | None: ...

    def prepare(self, data: Any) -> FloatArray:
        """Validate ``data`` and return it as a C-contiguous float64 array; raise on bad input."""
        ...

    def fit_minimal(self, data: FloatArray, samples: NDArray[np.int64]) -> tuple[FloatArray, NDArray[np.int8]]:
        ...

    def residuals(self, params: FloatArray, data: FloatArray) -> FloatArray:
        """Residual distances (N,) of every row of ``data`` under one model."""
        ...

    def refit(self, data: FloatArray, weights: FloatArray | None = None) -> FloatArray | None:
        """Least-squares fit on all rows of ``data`` (optionally weighted); None if degenerate."""
        ...

    def decode(self, params: FloatArray) -> Any:
        """The user-facing form of one parameter vector."""
        ...


MAX_COORDINATE = 1e15
"""Largest coordinate magnitude accepted: float64 resolves 0.125 there, and sums of squares of
10^6 such points stay far from overflow (at 1e200 eigenvalue solvers fail to converge)."""


def as_float_array(points: Any, what: str = "points") -> FloatArray:
    """``points`` as a float64 array (no copy when it is one), refusing what would convert with
    a loss or by accident: complex numbers (numpy drops the imaginary part with a warning),
    booleans, strings, dates, ragged rows, integers past float64."""
    try:
        raw = points if isinstance(points, np.ndarray) else np.asarray(points)
        kind = raw.dtype.kind
        if kind in "iufO":
            return np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: an integer past float64
        msg = f"{what} must be a numeric array, got {type(points).__name__}: {exc}"
        raise InvalidInputError(msg) from None
    msg = f"{what} must be a real numeric array, got dtype {raw.dtype}"
    raise InvalidInputError(msg)


def validate_points(points: Any, dims: tuple[int, ...], what: str = "points", *,
                    bounded: bool = True) -> FloatArray:
    """Return ``points`` as a C-contiguous (N, D) float64 array, D in ``dims``, finite and (when
    ``bounded``) within :data:`MAX_COORDINATE`; raise :class:`InvalidInputError` otherwise."""
    arr = as_float_array(points, what)
    if arr.ndim != 2 or arr.shape[1] not in dims:
        want = " or ".join(f"(N, {d})" for d in dims)
        msg = f"{what} must have shape {want}, got {arr.shape}"
        raise InvalidInputError(msg)
    if not np.isfinite(arr).all():  # a flat test first: 0.2 ms for 124,000 points, row-wise 2.7 ms
        bad = ~np.isfinite(arr).all(axis=1)
        first = int(np.flatnonzero(bad)[0])
        msg = f"{what} contain {int(bad.sum())} rows with NaN or inf values (first at row {first})"
        raise InvalidInputError(msg)
    top = float(np.abs(arr).max()) if arr.size and bounded else 0.0
    if top > MAX_COORDINATE:
        msg = (f"{what}: a coordinate reaches {top:.3g}, beyond the {MAX_COORDINATE:g} supported "
               f"(float64 resolves only {float(np.spacing(top)):.3g} there)")
        raise InvalidInputError(msg)
    return np.ascontiguousarray(arr)


def _normalise_weights(weights: FloatArray | None, n: int) -> FloatArray:
    if weights is None:
        return np.ones(n)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,):
        msg = f"weights must have shape ({n},), got {w.shape}"
        raise InvalidInputError(msg)
    if not np.isfinite(w).all() or (w < 0).any():
        msg = "weights must be finite and non-negative"
        raise InvalidInputError(msg)
    return w


def _weighted_pca(data: FloatArray, weights: FloatArray | None) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    w = _normalise_weights(weights, data.shape[0])
    ws = w.sum()
    if ws <= 0:
        return None
    c = (w @ data) / ws
    d = data - c
    cov = (d.T * w) @ d / ws
    evals, evecs = np.linalg.eigh(cov)
    return c, evals, evecs


class _KernelModel:
    """Shared machinery of the built-in models: batched minimal fits and residuals via kernels."""

    name: ClassVar[str]
    sample_size: ClassVar[int]
    num_params: ClassVar[int]
    residual_dof: ClassVar[int]
    kind: ClassVar[int]
    dims: ClassVar[tuple[int, ...]] = (3,)
    edge_ratio: float = 0.0

    def prepare(self, data: Any) -> FloatArray:
        arr = validate_points(data, self.dims)
        n = arr.shape[0]
        if n < self.sample_size:
            msg = f"{self.name} needs at least {self.sample_size} points, got {n}"
            raise InvalidInputError(msg)
        self._check_data(arr)
        return arr

    def _check_data(self, data: FloatArray) -> None:
        """Raise DegenerateDataError when no sample of ``data`` can determine the model."""

    def fit_minimal(self, data: FloatArray, samples: NDArray[np.int64]) -> tuple[FloatArray, NDArray[np.int8]]:
        b = samples.shape[0]
        params = np.empty((b, self.num_params))
        status = np.empty(b, dtype=np.int8)
        K.fit_minimal_batch(self.kind, data, samples, self.edge_ratio, params, status)
        return params, status

    def residuals(self, params: FloatArray, data: FloatArray) -> FloatArray:
        out = np.empty(data.shape[0])
        fn = K.residuals_sq_all if data.shape[0] * 8 >= K.PARALLEL_MIN_WORK else K.residuals_sq_all_serial
        fn(self.kind, np.ascontiguousarray(params, dtype=np.float64), data, out)
        return np.sqrt(out)


def _spread(data: FloatArray, off: int = 0, dim: int | None = None) -> tuple[FloatArray, float]:
    """Singular values of the centred columns ``off .. off + dim`` of ``data`` (all by default),
    largest first, and the largest as a scale.

    From the eigenvalues of the centred Gram matrix (one pass, no copy) when they resolve every
    singular value: its rounding errors are about 1e-16 of the largest eigenvalue, so a singular
    value of at least 1e-4 of the largest is known to 1e-8 of itself. Otherwise (nearly
    collinear or coplanar data, where degeneracy tests look) from the SVD of the centred data.
    """
    dim = data.shape[1] - off if dim is None else dim
    if data.shape[0] > 200_000:  # the spread of a large cloud is well estimated on a subset
        data = data[:: data.shape[0] // 100_000]
    if data.shape[0] == 0 or dim == 0:
        return np.zeros(0), 0.0
    ev = np.linalg.eigvalsh(K.centred_gram(data, off, dim))[::-1]
    if ev[0] > 0.0 and ev[-1] >= 1e-8 * ev[0]:
        sv = np.sqrt(ev)
    else:
        block = data[:, off : off + dim]
        sv = np.linalg.svd(block - block.mean(axis=0), compute_uv=False)
    return sv, float(sv[0]) if sv.size else 0.0


class Plane(_KernelModel):
    """Plane ``a x + b y + c z + d = 0`` with unit normal; residual is the point-plane distance."""

    name = "plane"
    sample_size = 3
    num_params = 4
    residual_dof = 1
    kind = K.PLANE

    def _check_data(self, data: FloatArray) -> None:
        sv, top = _spread(data)
        if top == 0.0 or sv[1] <= 1e-9 * top:
            msg = (
                f"all {data.shape[0]} points are collinear (second singular value {sv[1]:.3g} vs "
                f"largest {top:.3g}): a plane is not determined"
            )
            raise DegenerateDataError(msg)

    def refit(self, data: FloatArray, weights: FloatArray | None = None) -> FloatArray | None:
        if data.shape[0] < 3:
            return None
        pca = _weighted_pca(data, weights)
        if pca is None:
            return None
        c, evals, evecs = pca
        if evals[1] <= 1e-18 * max(evals[2], 1e-300):
            return None
        n = evecs[:, 0]
        return np.array([n[0], n[1], n[2], -float(n @ c)])

    def decode(self, params: FloatArray) -> FloatArray:
        """``(a, b, c, d)``, signed so that the largest component of the normal is positive."""
        p = np.array(params, dtype=np.float64)
        if p[np.argmax(np.abs(p[:3]))] < 0:
            p = -p
        p.flags.writeable = False
        return p


class _Line(_KernelModel):
    sample_size = 2
    dim: ClassVar[int]

    def _check_data(self, data: FloatArray) -> None:
        _, top = _spread(data)
        if top == 0.0:
            msg = f"all {data.shape[0]} points coincide: a line is not determined"
            raise DegenerateDataError(msg)

    def refit(self, data: FloatArray, weights: FloatArray | None = None) -> FloatArray | None:
        if data.shape[0] < 2:
            return None
        pca = _weighted_pca(data, weights)
        if pca is None:
            return None
        c, evals, evecs = pca
        if evals[-1] <= 0:
            return None
        return np.concatenate([c, evecs[:, -1]])

    def decode(self, params: FloatArray) -> tuple[FloatArray, FloatArray]:
        point = np.array(params[: self.dim], dtype=np.float64)
        direction = np.array(params[self.dim :], dtype=np.float64)
        # A canonical sign: the largest component of the direction is positive.
        if direction[np.argmax(np.abs(direction))] < 0:
            direction = -direction
        point.flags.writeable = False
        direction.flags.writeable = False
        return point, direction


class Line2D(_Line):
    """2-D line through ``point`` along unit ``direction``; residual is the distance to the line."""

    name = "line2d"
    num_params = 4
    residual_dof = 1
    kind = K.LINE2D
    dims = (2,)
    dim = 2


class Line3D(_Line):
    """3-D line through ``point`` along unit ``direction``; residual is the distance to the line."""

    name = "line3d"
    num_params = 6
    residual_dof = 2
    kind = K.LINE3D
    dims = (3,)
    dim = 3


class Sphere(_KernelModel):
    """Sphere ``(cx, cy, cz, radius)``; residual is ``| |p - c| - radius |``."""

    name = "sphere"
    sample_size = 4
    num_params = 4
    residual_dof = 1
    kind = K.SPHERE

    def _check_data(self, data: FloatArray) -> None:
        sv, top = _spread(data)
        if top == 0.0 or sv[2] <= 1e-9 * top:
            msg = (
                f"all {data.shape[0]} points are coplanar (third singular value {sv[2]:.3g} vs "
                f"largest {top:.3g}): a sphere is not determined"
            )
            raise DegenerateDataError(msg)

    def refit(self, data: FloatArray, weights: FloatArray | None = None) -> FloatArray | None:
        n = data.shape[0]
        if n < 4:
            return None
        w = _normalise_weights(weights, n)
        sw = np.sqrt(w)
        # Algebraic fit |p|^2 = 2 c.p + k, then Gauss-Newton on the geometric distance.
        origin = data.mean(axis=0)
        q = data - origin
        a = np.column_stack([2 * q, np.ones(n)]) * sw[:, None]
        b = (q * q).sum(axis=1) * sw
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        c = sol[:3]
        r2 = sol[3] + c @ c
        if not np.isfinite(r2) or r2 <= 0:
            return None
        r = np.sqrt(r2)
        for _ in range(10):
            d = q - c
            dist = np.linalg.norm(d, axis=1)
            if (dist == 0).any():
                break
            res = (dist - r) * sw
            jac = np.column_stack([-d / dist[:, None], -np.ones(n)]) * sw[:, None]
            step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
            c = c + step[:3]
            r = r + step[3]
            if np.abs(step).max() <= 1e-12 * max(r, 1.0):
                break
        if not np.isfinite(r) or r <= 0:
            return None
        return np.array([*(c + origin), abs(r)])

    def decode(self, params: FloatArray) -> FloatArray:
        p = np.array(params, dtype=np.float64)
        p.flags.writeable = False
        return p


def rigid_params_to_matrix(params: FloatArray) -> FloatArray:
    """(12,) row-major R then t into a 4x4 homogeneous matrix."""
    t = np.eye(4)
    t[:3, :3] = np.asarray(params[:9]).reshape(3, 3)
    t[:3, 3] = params[9:12]
    return t


class RigidTransform(_KernelModel):
    """Rigid transform ``T_target_source`` from 3-D/3-D correspondences.

    Data rows are ``(xs, ys, zs, xt, yt, zt)``: a source point and the target point it
    corresponds to. The residual is ``|R s + t - t_target|``. Minimal fits and refits use
    Kabsch/Umeyama (no scale) with the reflection fix; refits take per-correspondence weights.

    ``edge_ratio`` in (0, 1) enables the pairwise edge-length pre-test on each sample: every
    pair of sampled correspondences must keep its length within that ratio in both scans
    (Open3D's ``CorrespondenceCheckerBasedOnEdgeLength``); 0 disables it.
    """

    name = "rigid"
    sample_size = 3
    num_params = 12
    residual_dof = 3
    kind = K.RIGID
    dims = (6,)

    def __init__(self, edge_ratio: float = 0.0) -> None:
        if not 0.0 <= edge_ratio < 1.0:
            msg = f"edge_ratio must be in [0, 1), got {edge_ratio}"
            raise InvalidInputError(msg)
        self.edge_ratio = float(edge_ratio)

    def _check_data(self, data: FloatArray) -> None:
        for name, off in (("source", 0), ("target", 3)):
            sv, top = _spread(data, off, 3)
            if top == 0.0 or sv[1] <= 1e-9 * top:
                msg = (
                    f"all {data.shape[0]} {name} points are collinear (second singular value "
                    f"{sv[1]:.3g} vs largest {top:.3g}): a rigid transform is not determined"
                )
                raise DegenerateDataError(msg)

    def refit(self, data: FloatArray, weights: FloatArray | None = None) -> FloatArray | None:
        n = data.shape[0]
        if n < 3:
            return None
        w = _normalise_weights(weights, n)
        out = np.empty(12)
        if not K.kabsch(data[:, :3], data[:, 3:], w, out):  # strided views: no copies
            return None
        return out

    def decode(self, params: FloatArray) -> FloatArray:
        t = rigid_params_to_matrix(params)
        t.flags.writeable = False
        return t
