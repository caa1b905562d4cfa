"""Compiled hot loops of the engine: minimal fits, residuals, scoring and verification.

Everything here is numba ``@njit`` code on plain arrays, free of Python objects. A model is
named by an integer ``kind`` (see the constants) so that one compiled kernel serves every
built-in model; the branch on ``kind`` is taken once per point and predicted perfectly.

Determinism: batch kernels run one hypothesis per thread (``prange`` over hypotheses), each
hypothesis evaluated sequentially, so results do not depend on the number of threads.
Whole-data reductions use a fixed number of chunks, summed in order, for the same reason.

Threads: parallel kernels have serial twins (or a ``parallel`` flag) computing the same numbers on the
calling thread. The engine uses the parallel one only where a call has millions of residuals
to compute: waking threads costs more than small work, and on a machine whose cores are busy
an OpenMP barrier can wait a whole scheduler time slice for a descheduled thread.
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numba import njit, prange

# Open3D's wheel bundles a TBB too old for numba's TBB layer: numba would try it first and
# warn on every process. OpenMP first, unless the user chose a layer.
if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]

# Model kinds.
LINE2D = 0
LINE3D = 1
PLANE = 2
SPHERE = 3
RIGID = 4

# Scorers.
SCORE_RANSAC = 0
SCORE_MSAC = 1
SCORE_MLESAC = 2
SCORE_LMEDS = 3

# Verifiers.
VERIFY_NONE = 0
VERIFY_SPRT = 1
VERIFY_TDD = 2

# Status of a minimal sample.
STATUS_OK = 0
STATUS_DEGENERATE = 1
STATUS_PRETEST = 2  # rejected by a cheap test before fitting (e.g. edge lengths)

# Sine of the smallest angle a minimal sample may span before it counts as degenerate.
_DEGENERATE_SIN = 1e-7
_REDUCTION_CHUNKS = 64
# A kernel call goes parallel only with at least this many residuals to compute.
PARALLEL_MIN_WORK = 1 << 21
# A batch of hypotheses goes one per thread from this many residuals expected (a thread per
# hypothesis has no reduction to split: 5-10 % less time on the graph sampler's 3DMatch runs).
PARALLEL_MIN_BATCH_WORK = 1 << 17
_EM_ITERATIONS = 8


@njit(cache=True, inline="always")
def residual_sq(kind, p, data, i):  # pragma: no cover - compiled
    """Squared residual of row ``i`` of ``data`` under the model with parameters ``p``."""
    if kind == PLANE:
        r = p[0] * data[i, 0] + p[1] * data[i, 1] + p[2] * data[i, 2] + p[3]
        return r * r
    elif kind == RIGID:
        x = data[i, 0]
        y = data[i, 1]
        z = data[i, 2]
        ex = p[0] * x + p[1] * y + p[2] * z + p[9] - data[i, 3]
        ey = p[3] * x + p[4] * y + p[5] * z + p[10] - data[i, 4]
        ez = p[6] * x + p[7] * y + p[8] * z + p[11] - data[i, 5]
        return ex * ex + ey * ey + ez * ez
    elif kind == LINE3D:
        vx = data[i, 0] - p[0]
        vy = data[i, 1] - p[1]
        vz = data[i, 2] - p[2]
        t = vx * p[3] + vy * p[4] + vz * p[5]
        r = vx * vx + vy * vy + vz * vz - t * t
        return r if r > 0.0 else 0.0
    elif kind == LINE2D:
        vx = data[i, 0] - p[0]
        vy = data[i, 1] - p[1]
        c = vx * p[3] - vy * p[2]
        return c * c
    else:  # SPHERE
        dx = data[i, 0] - p[0]
        dy = data[i, 1] - p[1]
        dz = data[i, 2] - p[2]
        r = math.sqrt(dx * dx + dy * dy + dz * dz) - p[3]
        return r * r


@njit(cache=True)
def _fit_plane3(data, s, out):  # pragma: no cover - compiled
    i0, i1, i2 = s[0], s[1], s[2]
    ax = data[i1, 0] - data[i0, 0]
    ay = data[i1, 1] - data[i0, 1]
    az = data[i1, 2] - data[i0, 2]
    bx = data[i2, 0] - data[i0, 0]
    by = data[i2, 1] - data[i0, 1]
    bz = data[i2, 2] - data[i0, 2]
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    if nn <= _DEGENERATE_SIN * la * lb or nn == 0.0:
        return STATUS_DEGENERATE
    nx /= nn
    ny /= nn
    nz /= nn
    out[0] = nx
    out[1] = ny
    out[2] = nz
    out[3] = -(nx * data[i0, 0] + ny * data[i0, 1] + nz * data[i0, 2])
    return STATUS_OK


@njit(cache=True)
def _fit_line(data, s, dim, out):  # pragma: no cover - compiled
    i0, i1 = s[0], s[1]
    nn = 0.0
    scale = 0.0
    for k in range(dim):
        d = data[i1, k] - data[i0, k]
        nn += d * d
        scale += abs(data[i0, k]) + abs(data[i1, k])
    nn = math.sqrt(nn)
    if nn <= 1e-12 * scale or nn == 0.0:
        return STATUS_DEGENERATE
    for k in range(dim):
        out[k] = data[i0, k]
        out[dim + k] = (data[i1, k] - data[i0, k]) / nn
    return STATUS_OK


@njit(cache=True)
def _fit_sphere4(data, s, out):  # pragma: no cover - compiled
    # Centre c solves 2 q_k . c' = |q_k|^2 with q_k = p_k - p_0 and c = p_0 + c'.
    a = np.empty((3, 3))
    b = np.empty(3)
    norms = 1.0
    for k in range(3):
        sq = 0.0
        for j in range(3):
            q = data[s[k + 1], j] - data[s[0], j]
            a[k, j] = q
            sq += q * q
        b[k] = 0.5 * sq
        norms *= math.sqrt(sq)
    det = (
        a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
        - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
        + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
    )
    if abs(det) <= _DEGENERATE_SIN * norms or det == 0.0:
        return STATUS_DEGENERATE
    # Cramer's rule.
    c = np.empty(3)
    for col in range(3):
        m = a.copy()
        for k in range(3):
            m[k, col] = b[k]
        dc = (
            m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1])
            - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
            + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0])
        )
        c[col] = dc / det
    out[0] = data[s[0], 0] + c[0]
    out[1] = data[s[0], 1] + c[1]
    out[2] = data[s[0], 2] + c[2]
    out[3] = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    return STATUS_OK


@njit(cache=True)
def _triangle_degenerate(data, s, off):  # pragma: no cover - compiled
    ax = data[s[1], off] - data[s[0], off]
    ay = data[s[1], off + 1] - data[s[0], off + 1]
    az = data[s[1], off + 2] - data[s[0], off + 2]
    bx = data[s[2], off] - data[s[0], off]
    by = data[s[2], off + 1] - data[s[0], off + 1]
    bz = data[s[2], off + 2] - data[s[0], off + 2]
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    return nn <= _DEGENERATE_SIN * la * lb or nn == 0.0


@njit(cache=True)
def _edge_lengths_agree(data, s, m, ratio):  # pragma: no cover - compiled
    r2 = ratio * ratio
    for a in range(m):
        for b in range(a + 1, m):
            ds = 0.0
            dt = 0.0
            for k in range(3):
                u = data[s[a], k] - data[s[b], k]
                v = data[s[a], 3 + k] - data[s[b], 3 + k]
                ds += u * u
                dt += v * v
            if ds < r2 * dt or dt < r2 * ds:
                return False
    return True


@njit(cache=True, inline="always")
def _edge_sq(data, a, b, off):  # pragma: no cover - compiled
    x = data[a, off] - data[b, off]
    y = data[a, off + 1] - data[b, off + 1]
    z = data[a, off + 2] - data[b, off + 2]
    return x * x + y * y + z * z


@njit(cache=True, inline="always")
def _edges3_agree(data, i, j, k, r2):  # pragma: no cover - compiled
    """The edge-length test of a 3-correspondence sample on squared lengths."""
    for a, b in ((i, j), (j, k), (i, k)):
        ds = _edge_sq(data, a, b, 0)
        dt = _edge_sq(data, a, b, 3)
        if ds < r2 * dt or dt < r2 * ds:
            return False
    return True


@njit(cache=True)
def centred_gram(data, off, dim):  # pragma: no cover - compiled
    """``C^T C`` of the centred columns ``off .. off + dim`` of ``data`` (two passes: the mean,
    then the products), read in place: no copy of a strided column block."""
    n = data.shape[0]
    if dim == 3:  # the common case in scalars (the generic loops below are 5x slower)
        m0 = m1 = m2 = 0.0
        for i in range(n):
            m0 += data[i, off]
            m1 += data[i, off + 1]
            m2 += data[i, off + 2]
        m0 /= n
        m1 /= n
        m2 /= n
        g00 = g01 = g02 = g11 = g12 = g22 = 0.0
        for i in range(n):
            d0 = data[i, off] - m0
            d1 = data[i, off + 1] - m1
            d2 = data[i, off + 2] - m2
            g00 += d0 * d0
            g01 += d0 * d1
            g02 += d0 * d2
            g11 += d1 * d1
            g12 += d1 * d2
            g22 += d2 * d2
        out = np.empty((3, 3))
        out[0, 0], out[0, 1], out[0, 2] = g00, g01, g02
        out[1, 0], out[1, 1], out[1, 2] = g01, g11, g12
        out[2, 0], out[2, 1], out[2, 2] = g02, g12, g22
        return out
    mean = np.zeros(dim)
    for i in range(n):
        for k in range(dim):
            mean[k] += data[i, off + k]
    for k in range(dim):
        mean[k] /= n
    out = np.zeros((dim, dim))
    d = np.empty(dim)
    for i in range(n):
        for k in range(dim):
            d[k] = data[i, off + k] - mean[k]
        for a in range(dim):
            for b in range(a, dim):
                out[a, b] += d[a] * d[b]
    for a in range(dim):
        for b in range(a):
            out[a, b] = out[b, a]
    return out


@njit(cache=True)
def kabsch(src, tgt, w, out):  # pragma: no cover - compiled
    """Weighted least-squares rotation and translation with ``tgt ~ R src + t``.

    ``src`` and ``tgt`` are (m, 3), ``w`` (m,) non-negative weights. Writes R row-major
    then t into ``out`` (12,). Returns False when the weights sum to zero.
    """
    m = src.shape[0]
    # the sums in scalars, in the order of the loops they replace (the same numbers, 1.5x faster)
    ws = s0 = s1 = s2 = q0 = q1 = q2 = 0.0
    for i in range(m):
        wi = w[i]
        ws += wi
        s0 += wi * src[i, 0]
        s1 += wi * src[i, 1]
        s2 += wi * src[i, 2]
        q0 += wi * tgt[i, 0]
        q1 += wi * tgt[i, 1]
        q2 += wi * tgt[i, 2]
    if ws <= 0.0:
        return False
    cs = np.array([s0 / ws, s1 / ws, s2 / ws])
    ct = np.array([q0 / ws, q1 / ws, q2 / ws])
    h00 = h01 = h02 = h10 = h11 = h12 = h20 = h21 = h22 = 0.0
    for i in range(m):
        wi = w[i]
        a0 = src[i, 0] - cs[0]
        a1 = src[i, 1] - cs[1]
        a2 = src[i, 2] - cs[2]
        b0 = tgt[i, 0] - ct[0]
        b1 = tgt[i, 1] - ct[1]
        b2 = tgt[i, 2] - ct[2]
        h00 += wi * a0 * b0
        h01 += wi * a0 * b1
        h02 += wi * a0 * b2
        h10 += wi * a1 * b0
        h11 += wi * a1 * b1
        h12 += wi * a1 * b2
        h20 += wi * a2 * b0
        h21 += wi * a2 * b1
        h22 += wi * a2 * b2
    h = np.array([[h00, h01, h02], [h10, h11, h12], [h20, h21, h22]])
    u, _, vt = np.linalg.svd(h)
    # R = V diag(1, 1, det(V U^T)) U^T  (the reflection fix)
    v = vt.T
    ut = u.T
    r = v @ ut
    det = (
        r[0, 0] * (r[1, 1] * r[2, 2] - r[1, 2] * r[2, 1])
        - r[0, 1] * (r[1, 0] * r[2, 2] - r[1, 2] * r[2, 0])
        + r[0, 2] * (r[1, 0] * r[2, 1] - r[1, 1] * r[2, 0])
    )
    if det < 0.0:
        for a in range(3):
            v[a, 2] = -v[a, 2]
        r = v @ ut
    for a in range(3):
        for b in range(3):
            out[3 * a + b] = r[a, b]
    for a in range(3):
        out[9 + a] = ct[a] - (r[a, 0] * cs[0] + r[a, 1] * cs[1] + r[a, 2] * cs[2])
    return True


@njit(cache=True)
def _triangle_frame(data, s, off, cen, frame):  # pragma: no cover - compiled
    """Centroid and right-handed orthonormal frame (e1, e2, n) of a sample's triangle."""
    for k in range(3):
        cen[k] = (data[s[0], off + k] + data[s[1], off + k] + data[s[2], off + k]) / 3.0
    ax = data[s[1], off] - data[s[0], off]
    ay = data[s[1], off + 1] - data[s[0], off + 1]
    az = data[s[1], off + 2] - data[s[0], off + 2]
    bx = data[s[2], off] - data[s[0], off]
    by = data[s[2], off + 1] - data[s[0], off + 1]
    bz = data[s[2], off + 2] - data[s[0], off + 2]
    la = math.sqrt(ax * ax + ay * ay + az * az)
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    ln = math.sqrt(nx * nx + ny * ny + nz * nz)
    e1x, e1y, e1z = ax / la, ay / la, az / la
    nx, ny, nz = nx / ln, ny / ln, nz / ln
    frame[0, 0], frame[0, 1], frame[0, 2] = e1x, e1y, e1z
    frame[1, 0] = ny * e1z - nz * e1y
    frame[1, 1] = nz * e1x - nx * e1z
    frame[1, 2] = nx * e1y - ny * e1x
    frame[2, 0], frame[2, 1], frame[2, 2] = nx, ny, nz


@njit(cache=True)
def _kabsch3(data, s, out):  # pragma: no cover - compiled
    """Kabsch for a 3-correspondence sample in closed form (no SVD).

    Three centred points span a plane, so the cross-covariance has rank 2 and the optimal
    rotation maps the source triangle's normal to plus or minus the target's, with the best
    2-D rotation in the plane: the same solution as the SVD with the reflection fix.
    """
    cs = np.empty(3)
    ct = np.empty(3)
    fs = np.empty((3, 3))  # rows e1, e2, n
    ft = np.empty((3, 3))
    _triangle_frame(data, s, 0, cs, fs)
    _triangle_frame(data, s, 3, ct, ft)
    # complex sums z = sum conj(a) b for the two proper choices of target frame
    zr = 0.0
    zi = 0.0
    wr = 0.0
    wi = 0.0
    for i in range(3):
        ax = ay = bx = by = 0.0
        for k in range(3):
            u = data[s[i], k] - cs[k]
            v = data[s[i], 3 + k] - ct[k]
            ax += u * fs[0, k]
            ay += u * fs[1, k]
            bx += v * ft[0, k]
            by += v * ft[1, k]
        zr += ax * bx + ay * by
        zi += ax * by - ay * bx
        wr += ax * bx - ay * by  # target frame (e1, -e2, -n)
        wi += -ax * by - ay * bx
    sign = 1.0
    if wr * wr + wi * wi > zr * zr + zi * zi:
        zr, zi, sign = wr, wi, -1.0
    mag = math.sqrt(zr * zr + zi * zi)
    if mag == 0.0:
        return False
    c = zr / mag
    sn = zi / mag
    # R = Ft^T R2 Fs, with Ft rows (f1, sign f2, sign n) and R2 the in-plane rotation
    for a in range(3):
        g1 = ft[0, a]
        g2 = sign * ft[1, a]
        g3 = sign * ft[2, a]
        for b in range(3):
            out[3 * a + b] = (g1 * (c * fs[0, b] - sn * fs[1, b]) + g2 * (sn * fs[0, b] + c * fs[1, b])
                              + g3 * fs[2, b])
    for a in range(3):
        out[9 + a] = ct[a] - (out[3 * a] * cs[0] + out[3 * a + 1] * cs[1] + out[3 * a + 2] * cs[2])
    return True


@njit(cache=True)
def _fit_rigid3(data, s, m, edge_ratio, out):  # pragma: no cover - compiled
    if edge_ratio > 0.0 and not _edge_lengths_agree(data, s, m, edge_ratio):
        return STATUS_PRETEST
    if _triangle_degenerate(data, s, 0) or _triangle_degenerate(data, s, 3):
        return STATUS_DEGENERATE
    if m == 3:
        return STATUS_OK if _kabsch3(data, s, out) else STATUS_DEGENERATE
    src = np.empty((m, 3))
    tgt = np.empty((m, 3))
    w = np.ones(m)
    for i in range(m):
        for k in range(3):
            src[i, k] = data[s[i], k]
            tgt[i, k] = data[s[i], 3 + k]
    if not kabsch(src, tgt, w, out):
        return STATUS_DEGENERATE
    return STATUS_OK


@njit(cache=True)
def fit_minimal_batch(kind, data, samples, edge_ratio, params, status):  # pragma: no cover
    """Fit one model per row of ``samples`` (B, s) into ``params`` (B, P); ``status`` (B,).

    Serial on purpose: a minimal fit costs tens of nanoseconds, less than waking threads.
    """
    n = samples.shape[0]
    r2 = edge_ratio * edge_ratio
    for h in range(n):
        if kind == RIGID and edge_ratio > 0.0 and samples.shape[1] == 3:
            # the edge-length test inline, on scalars: most outlier samples end here
            if not _edges3_agree(data, samples[h, 0], samples[h, 1], samples[h, 2], r2):
                status[h] = STATUS_PRETEST
                continue
            s = samples[h]
            status[h] = _fit_rigid3(data, s, 3, 0.0, params[h])
            continue
        s = samples[h]
        out = params[h]
        if kind == PLANE:
            status[h] = _fit_plane3(data, s, out)
        elif kind == RIGID:
            status[h] = _fit_rigid3(data, s, s.shape[0], edge_ratio, out)
        elif kind == LINE3D:
            status[h] = _fit_line(data, s, 3, out)
        elif kind == LINE2D:
            status[h] = _fit_line(data, s, 2, out)
        else:
            status[h] = _fit_sphere4(data, s, out)


@njit(cache=True)
def _mixture_nll(buf, n, sigma_sq, dof, nu):  # pragma: no cover - compiled
    """MLESAC: EM estimate of the inlier ratio, then the negative log-likelihood."""
    norm = (2.0 * math.pi * sigma_sq) ** (-0.5 * dof)
    p_out = 1.0 / nu
    gamma = 0.5
    for _ in range(_EM_ITERATIONS):
        acc = 0.0
        for j in range(n):
            pi = gamma * norm * math.exp(-0.5 * buf[j] / sigma_sq)
            po = (1.0 - gamma) * p_out
            acc += pi / (pi + po)
        gamma = acc / n
        if gamma < 1e-9:
            gamma = 1e-9
        elif gamma > 1.0 - 1e-9:
            gamma = 1.0 - 1e-9
    nll = 0.0
    for j in range(n):
        pi = gamma * norm * math.exp(-0.5 * buf[j] / sigma_sq)
        nll -= math.log(pi + (1.0 - gamma) * p_out)
    return nll, gamma


@njit(cache=True)
def _lmeds_cost(buf, n, sample_size):  # pragma: no cover - compiled
    """LMedS: the median squared residual and the inliers within 2.5 robust sigmas."""
    med = np.median(buf[:n])
    sigma = 1.4826 * (1.0 + 5.0 / max(n - sample_size, 1)) * math.sqrt(med)
    cut = (2.5 * sigma) ** 2
    cnt = 0
    for j in range(n):
        if buf[j] <= cut:
            cnt += 1
    return med, cnt


@njit(cache=True)
def _score_one(kind, p, data, thr_sq, scorer, sample_size, sigma_sq, dof, nu,
               verifier, log_a, log_in, log_out, tdd_idx):  # pragma: no cover - compiled
    """Verify and score one hypothesis. Returns (cost, inliers, evaluated, rejected, aux)."""
    n = data.shape[0]
    if verifier == VERIFY_TDD:
        for j in range(tdd_idx.shape[0]):
            if residual_sq(kind, p, data, tdd_idx[j]) > thr_sq:
                return np.inf, 0, tdd_idx.shape[0], True, 0.0
    need_buf = scorer == SCORE_MLESAC or scorer == SCORE_LMEDS
    buf = np.empty(n if need_buf else 0)
    inl = 0
    cost = 0.0
    lam = 0.0
    for j in range(n):
        r2 = residual_sq(kind, p, data, j)
        if need_buf:
            buf[j] = r2
        if r2 <= thr_sq:
            inl += 1
            cost += r2
            lam += log_in
        else:
            cost += thr_sq
            lam += log_out
        if verifier == VERIFY_SPRT and lam > log_a:
            return np.inf, inl, j + 1, True, 0.0
    aux = 0.0
    if scorer == SCORE_RANSAC:
        cost = -float(inl)
    elif scorer == SCORE_MLESAC:
        cost, aux = _mixture_nll(buf, n, sigma_sq, dof, nu)
    elif scorer == SCORE_LMEDS:
        cost, inl = _lmeds_cost(buf, n, sample_size)
    return cost, inl, n, False, aux


@njit(cache=True)
def _score_rows(rows, kind, params, data, thr_sq, scorer, sample_size, sigma_sq, dof, nu,
                verifier, log_a, log_in, log_out, tdd_idx, cost, inliers, evaluated, rejected, aux):  # pragma: no cover
    for q in range(rows.shape[0]):
        h = rows[q]
        c, i, e, r, a = _score_one(kind, params[h], data, thr_sq, scorer, sample_size, sigma_sq,
                                   dof, nu, verifier, log_a, log_in, log_out, tdd_idx[h])
        cost[h] = c
        inliers[h] = i
        evaluated[h] = e
        rejected[h] = r
        aux[h] = a


@njit(cache=True, parallel=True)
def _score_rows_parallel(rows, kind, params, data, thr_sq, scorer, sample_size, sigma_sq, dof, nu,
                         verifier, log_a, log_in, log_out, tdd_idx, cost, inliers, evaluated, rejected,
                         aux):  # pragma: no cover
    for q in prange(rows.shape[0]):
        h = rows[q]
        c, i, e, r, a = _score_one(kind, params[h], data, thr_sq, scorer, sample_size, sigma_sq,
                                   dof, nu, verifier, log_a, log_in, log_out, tdd_idx[h])
        cost[h] = c
        inliers[h] = i
        evaluated[h] = e
        rejected[h] = r
        aux[h] = a


def score_batch(kind, params, status, data, thr_sq, scorer, sample_size, sigma_sq, dof, nu,
                verifier, log_a, log_in, log_out, tdd_idx, cost, inliers, evaluated, rejected, aux,
                parallel=False):
    """Verify and score every hypothesis with ``status == STATUS_OK``; others get cost inf.

    Only the fitted rows reach the compiled loop (most samples of a hard problem are rejected
    before fitting); ``parallel`` puts one hypothesis per thread.
    """
    cost.fill(np.inf)
    inliers.fill(0)
    evaluated.fill(0)
    rejected.fill(False)
    aux.fill(0.0)
    rows = np.flatnonzero(status == STATUS_OK)
    if rows.size:
        fn = _score_rows_parallel if parallel else _score_rows
        fn(rows, kind, params, data, thr_sq, scorer, sample_size, sigma_sq, dof, nu, verifier, log_a, log_in,
           log_out, tdd_idx, cost, inliers, evaluated, rejected, aux)


@njit(cache=True, parallel=True)
def residuals_sq_all(kind, p, data, out):  # pragma: no cover - compiled
    """Squared residuals of every row of ``data`` under one model."""
    for j in prange(data.shape[0]):
        out[j] = residual_sq(kind, p, data, j)


@njit(cache=True)
def residuals_sq_all_serial(kind, p, data, out):  # pragma: no cover - compiled
    for j in range(data.shape[0]):
        out[j] = residual_sq(kind, p, data, j)


@njit(cache=True)
def mixture_nll(r2, sigma_sq, dof, nu):  # pragma: no cover - compiled
    """MLESAC cost and inlier ratio of squared residuals ``r2``."""
    return _mixture_nll(r2, r2.shape[0], sigma_sq, dof, nu)


@njit(cache=True)
def lmeds_cost(r2, sample_size):  # pragma: no cover - compiled
    """LMedS cost (median squared residual) and robust inlier count of ``r2``."""
    buf = r2.copy()
    return _lmeds_cost(buf, buf.shape[0], sample_size)


@njit(cache=True)
def floyd_from_uniform(u, upper, out):  # pragma: no cover - compiled
    """Floyd's sampling without replacement, driven by given uniforms ``u`` (B, s) in [0, 1).

    Row ``h`` of ``out`` gets ``s`` distinct integers in ``[0, upper[h])``. The randomness comes
    from the caller's seeded generator, so the draw is reproducible.
    """
    b, s = u.shape
    for h in range(b):
        for j in range(s):
            bound = upper[h] - s + j + 1
            r = min(np.int64(u[h, j] * bound), bound - 1)
            for k in range(j):
                if out[h, k] == r:
                    r = bound - 1
                    break
            out[h, j] = r


@njit(cache=True)
def scan_batch(cost, inliers, status, rejected, evaluated, best_cost, best_inliers, n, sample_size,
               log_failure, alpha, w_cap, t0, min_iterations, need, stop_inliers, use_bound):  # pragma: no cover
    """Walk a scored batch in order, as a sequential loop would, and find where it stops.

    Follows the running best (by cost) and the adaptive bound
    ``log(1 - p) / log(1 - w^s (1 - alpha))`` of its inlier ratio ``w`` (capped at ``w_cap``);
    stops at the first hypothesis where the bound (if ``use_bound``) or the consensus size
    ``stop_inliers`` (if positive) is met, both only from ``min_iterations`` on.

    Returns (length used, stop code 0 none / 1 confidence / 2 consensus, index of the best in
    the used part or -1, degenerate, pre-test rejected, fitted, verifier-rejected, evaluated).
    """
    b = cost.shape[0]
    run_cost = best_cost
    run_inl = best_inliers
    bound = np.inf
    if run_inl > 0:
        w = min(run_inl / n, w_cap)
        p_good = w**sample_size * (1.0 - alpha)
        bound = 0.0 if p_good >= 1.0 else log_failure / math.log1p(-p_good)
    best_idx = -1
    deg = 0
    pre = 0
    ok = 0
    rej = 0
    ev = 0
    for j in range(b):
        st = status[j]
        if st == STATUS_DEGENERATE:
            deg += 1
        elif st == STATUS_PRETEST:
            pre += 1
        else:
            ok += 1
        if rejected[j]:
            rej += 1
        ev += evaluated[j]
        if cost[j] < run_cost:
            run_cost = cost[j]
            run_inl = inliers[j]
            best_idx = j
            w = min(run_inl / n, w_cap)
            if w <= 0.0:
                bound = np.inf
            else:
                p_good = w**sample_size * (1.0 - alpha)
                bound = 0.0 if p_good >= 1.0 else log_failure / math.log1p(-p_good)
        it = t0 + j + 1
        if it >= min_iterations:
            if stop_inliers > 0 and run_inl >= stop_inliers:
                return j + 1, 2, best_idx, deg, pre, ok, rej, ev
            if use_bound and run_inl >= need and it >= bound:
                return j + 1, 1, best_idx, deg, pre, ok, rej, ev
    return b, 0, best_idx, deg, pre, ok, rej, ev


@njit(cache=True)
def _truncated_chunk(kind, p, data, thr_sq, lo, hi):  # pragma: no cover - compiled
    k = 0
    s = 0.0
    for j in range(lo, hi):
        v = residual_sq(kind, p, data, j)
        if v <= thr_sq:
            k += 1
            s += v
        else:
            s += thr_sq
    return k, s


@njit(cache=True, parallel=True)
def truncated_eval(kind, p, data, thr_sq):  # pragma: no cover - compiled
    """Inlier count and MSAC cost of one model on all of ``data`` in one pass, no residual array.

    Summed in a fixed number of chunks, in order, so the result does not depend on threads
    (:func:`truncated_eval_serial` gives the same numbers on the calling thread).
    """
    n = data.shape[0]
    chunks = _REDUCTION_CHUNKS
    cnt = np.zeros(chunks, dtype=np.int64)
    acc = np.zeros(chunks)
    step = (n + chunks - 1) // chunks
    for c in prange(chunks):
        cnt[c], acc[c] = _truncated_chunk(kind, p, data, thr_sq, c * step, min(n, c * step + step))
    total = 0.0
    for c in range(chunks):
        total += acc[c]
    return cnt.sum(), total


@njit(cache=True)
def truncated_eval_serial(kind, p, data, thr_sq):  # pragma: no cover - compiled
    n = data.shape[0]
    chunks = _REDUCTION_CHUNKS
    step = (n + chunks - 1) // chunks
    cnt = 0
    total = 0.0
    for c in range(chunks):
        k, a = _truncated_chunk(kind, p, data, thr_sq, c * step, min(n, c * step + step))
        cnt += k
        total += a
    return cnt, total


@njit(cache=True)
def rigid_residuals_sq_cols(p, cols, out):  # pragma: no cover - compiled
    """Squared residuals of a rigid model on correspondences stored by column, ``cols`` (6, N):
    the same numbers as :func:`residual_sq` on the rows, in a loop that vectorises."""
    r00, r01, r02, r10, r11, r12 = p[0], p[1], p[2], p[3], p[4], p[5]
    r20, r21, r22, t0, t1, t2 = p[6], p[7], p[8], p[9], p[10], p[11]
    sx, sy, sz, tx, ty, tz = cols[0], cols[1], cols[2], cols[3], cols[4], cols[5]
    for j in range(cols.shape[1]):
        x = sx[j]
        y = sy[j]
        z = sz[j]
        ex = r00 * x + r01 * y + r02 * z + t0 - tx[j]
        ey = r10 * x + r11 * y + r12 * z + t1 - ty[j]
        ez = r20 * x + r21 * y + r22 * z + t2 - tz[j]
        out[j] = ex * ex + ey * ey + ez * ez


@njit(cache=True)
def rigid_truncated_eval_cols(p, cols, thr_sq, buf):  # pragma: no cover - compiled
    """:func:`truncated_eval_serial` of a rigid model on ``cols`` (6, N), with the same numbers
    (the same chunks, summed in the same order) at half its time: the residuals first, into
    ``buf`` (N,), in a loop that vectorises, then the inlier count and the chunked sum."""
    rigid_residuals_sq_cols(p, cols, buf)
    n = buf.shape[0]
    cnt = 0
    for j in range(n):
        cnt += buf[j] <= thr_sq
    chunks = _REDUCTION_CHUNKS
    step = (n + chunks - 1) // chunks
    total = 0.0
    for c in range(chunks):
        acc = 0.0
        for j in range(c * step, min(n, c * step + step)):
            v = buf[j]
            acc += v if v <= thr_sq else thr_sq
        total += acc
    return cnt, total
