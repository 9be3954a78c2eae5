"""The geometric measure's compiled per-query path (numba): bearings -> pose, covariance, cell masses, unknown test.

One call of :func:`locate_rows` answers ``B`` bearing vectors as they were sent
(radians or degrees, NaN = unseen), each from that row alone and in a fixed
order, so a row answered in a group equals the row answered alone, bit for bit.
Per row:

1. **Start.**  World frame: the linear least-squares intersection of the sight
   lines ``n_j . (l_j - p) = 0`` (``n_j`` the unit normal of bearing ``b_j``).
   Robot frame: the same constraints with the unknown heading ``h`` written
   linearly in ``(cos h, sin h, A, B)`` (``A = p . (cos h, sin h)``,
   ``B = p . (sin h, -cos h)``): the null vector of a 4 x 4 normal matrix (inverse
   iteration), then ``h`` as the circular mean of ``theta_j(p) - b_j``, which
   also settles the sign the line constraints cannot see.
2. **Maximum likelihood.**  Gauss-Newton on the wrapped angular residuals
   ``r_j = wrap(b_j - theta_j(p) [+ h])`` with step halving while the cost rises.
3. **Covariance.**  ``sigma^2 (J^T J)^-1`` at the estimate (inverse Fisher
   information); a pose the seen landmarks do not fix (information whose
   determinant over its mean eigenvalue's power is below :data:`DEGENERATE`) is *degenerate*.
4. **Cell masses.**  The mass of the Laplace Gaussian ``N(p, C)`` (with its
   correlation) in every rectangular cell of the room, from the bivariate normal
   CDF at the grid's corners (Genz's algorithm after Drezner & Wesolowsky, exact
   to about 1e-15), normalised over the room.
5. **Unknown place.**  ``d^2 = sum r_j^2 / sigma^2`` against the chi-square
   quantile with ``s - 2`` (world) or ``s - 3`` (robot) degrees of freedom.

The model travels in two flat read-only arrays (:func:`pack_model`), so a call
costs numba's dispatcher six type checks, not a dozen.  The numpy/scipy reference
of the same answer is :mod:`service.core.geometric_reference`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

_TWO_PI = 2.0 * math.pi
_DEG_TO_RAD = math.pi / 180.0
_SQRT2 = math.sqrt(2.0)

#: relative determinant of the information matrix (:func:`_relative_det`) below which a pose is not fixed
DEGENERATE = 1e-9
#: standardised distance beyond which a grid corner's normal CDF is taken as 0 or 1 in that coordinate
CDF_CUT = 9.0
#: Gauss-Newton: most iterations, and the step (metres and radians) below which it has converged
MAX_ITER = 50
STEP_TOL = 1e-10
#: restarts per axis of :func:`robust_pose`
RESTARTS = 3
#: inverse-iteration steps of the robot-frame start
INVERSE_ITER = 12
#: a Gauss-Newton step moves at most this share of the distance to the nearest seen landmark (and 0.5 rad in heading)
STEP_SHARE = 0.5

#: reason codes of an answer (column ``REASON``)
OK, RESIDUALS, TOO_FEW, DEGENERATE_POSE, NOT_FINITE = 0, 1, 2, 3, 4

# columns after the K cell probabilities
X, Y, SXX, SXY, SYY, HEADING, HEADING_VAR, CELL, UNKNOWN, REASON, D2, DOF, SEEN = range(13)
#: columns of a row beyond the cell probabilities
EXTRA = 13

# Gauss-Legendre half-rules of Genz's BVN: 6, 12 and 20 points (the nodes x in (0, 1) and their weights)


def _half_rule(n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return np.ascontiguousarray(weights[: n // 2]), np.ascontiguousarray(-nodes[: n // 2])


_W6, _X6 = _half_rule(6)
_W12, _X12 = _half_rule(12)
_W20, _X20 = _half_rule(20)

_F8_1D_RO = types.Array(types.float64, 1, "C", readonly=True)
_I8_1D_RO = types.Array(types.intp, 1, "C", readonly=True)
_F8_2D = types.float64[:, ::1]
_B1_1D = types.boolean[::1]
_LOCATE_SIGNATURE = types.intp(_F8_1D_RO, _I8_1D_RO, _F8_2D, _B1_1D, types.boolean, _F8_2D)


def pack_model(
    landmarks: NDArray[np.float64],
    usable: NDArray[np.bool_],
    sigma: float,
    thresholds: NDArray[np.float64],
    x_edges: NDArray[np.float64],
    y_edges: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """The model as the two flat read-only arrays :func:`locate_rows` takes.

    Args (``L`` landmarks, a grid of ``rows x cols`` cells):
        landmarks: ``(L, 2)`` positions, metres (rows not ``usable`` are ignored).
        usable: ``(L,)`` landmarks trusted for localization.
        sigma: bearing noise std, radians (> 0).
        thresholds: ``(L + 1,)`` chi-square quantile per degree of freedom (entry 0: ``inf``).
        x_edges, y_edges: ``(cols + 1,)``, ``(rows + 1,)`` increasing cell edges, metres.

    Returns ``(floats, ints)``: ``sigma, landmarks, thresholds, x_edges, y_edges``
    flattened in that order, and ``L, rows, cols, usable``.
    """
    L = landmarks.shape[0]
    ints = np.concatenate([[L, y_edges.size - 1, x_edges.size - 1], usable.astype(np.intp)]).astype(np.intp)
    lm = np.where(usable[:, None], landmarks, 0.0)
    floats = np.concatenate([[sigma], lm.ravel(), thresholds, x_edges, y_edges]).astype(np.float64)
    floats = np.ascontiguousarray(floats)
    ints = np.ascontiguousarray(ints)
    floats.flags.writeable = False
    ints.flags.writeable = False
    return floats, ints


@njit(cache=True, nogil=True)
def _phi(x: float) -> float:  # pragma: no cover - compiled
    """The standard normal CDF."""
    return 0.5 * math.erfc(-x / _SQRT2)


@njit(cache=True, nogil=True)
def bvn_upper(h: float, k: float, r: float) -> float:  # pragma: no cover - compiled
    """``P(X > h, Y > k)`` for a standard bivariate normal of correlation ``r`` (Genz's BVNU, |error| < 1e-15)."""
    if r == 0.0:
        return _phi(-h) * _phi(-k)
    ar = abs(r)
    if ar < 0.3:
        w, xg = _W6, _X6
    elif ar < 0.75:
        w, xg = _W12, _X12
    else:
        w, xg = _W20, _X20
    n = w.shape[0]
    hk = h * k
    bvn = 0.0
    if ar < 0.925:
        hs = (h * h + k * k) / 2.0
        asr = math.asin(r) / 2.0
        for i in range(n):
            for sgn in (-1.0, 1.0):
                sn = math.sin(asr * (1.0 + sgn * xg[i]))
                bvn += w[i] * math.exp((sn * hk - hs) / (1.0 - sn * sn))
        bvn = bvn * asr / _TWO_PI + _phi(-h) * _phi(-k)
    else:
        if r < 0.0:
            k = -k
            hk = -hk
        if ar < 1.0:
            as_ = (1.0 - r) * (1.0 + r)
            a = math.sqrt(as_)
            bs = (h - k) ** 2
            asr = -(bs / as_ + hk) / 2.0
            c = (4.0 - hk) / 8.0
            d = (12.0 - hk) / 80.0
            if asr > -100.0:
                bvn = a * math.exp(asr) * (1.0 - c * (bs - as_) * (1.0 - d * bs) / 3.0 + c * d * as_ * as_)
            if hk > -100.0:
                b = math.sqrt(bs)
                sp = math.sqrt(_TWO_PI) * _phi(-b / a)
                bvn -= math.exp(-hk / 2.0) * sp * b * (1.0 - c * bs * (1.0 - d * bs) / 3.0)
            a = a / 2.0
            acc = 0.0
            for i in range(n):
                for sgn in (-1.0, 1.0):
                    xs = (a * (1.0 + sgn * xg[i])) ** 2
                    asr = -(bs / xs + hk) / 2.0
                    if asr > -100.0:
                        sp = 1.0 + c * xs * (1.0 + 5.0 * d * xs)
                        rs = math.sqrt(1.0 - xs)
                        ep = math.exp(-(hk / 2.0) * xs / (1.0 + rs) ** 2) / rs
                        acc += w[i] * math.exp(asr) * (sp - ep)
            bvn = (a * acc - bvn) / _TWO_PI
        if r > 0.0:
            bvn += _phi(-max(h, k))
        elif h >= k:
            bvn = -bvn
        else:
            low = _phi(k) - _phi(h) if h < 0.0 else _phi(-h) - _phi(-k)
            bvn = low - bvn
    return min(1.0, max(0.0, bvn))


@njit(cache=True, nogil=True)
def _lower_cdf(a: float, b: float, r: float) -> float:  # pragma: no cover - compiled
    """``P(X < a, Y < b)`` of a standard bivariate normal of correlation ``r``, with the far corners short-cut."""
    if a < -CDF_CUT or b < -CDF_CUT:
        return 0.0
    if a > CDF_CUT:
        return _phi(b)
    if b > CDF_CUT:
        return _phi(a)
    return bvn_upper(-a, -b, r)


@njit(cache=True, nogil=True)
def cell_masses(
    mx: float,
    my: float,
    sxx: float,
    sxy: float,
    syy: float,
    x_edges: NDArray[np.float64],
    y_edges: NDArray[np.float64],
    corner: NDArray[np.float64],
    out: NDArray[np.float64],
) -> float:  # pragma: no cover - compiled
    """Write into ``out`` ``(rows * cols,)`` the mass of ``N((mx, my), [[sxx, sxy], [sxy, syy]])`` in each cell,
    normalised over the room (cells row by row from the bottom left); return the mass in the room before it.

    ``corner`` ``((rows + 1) * (cols + 1),)`` is scratch space.  When the room holds no
    mass at all (the Gaussian lies far outside it) the cell nearest the mean gets 1.
    """
    nc = x_edges.shape[0] - 1
    nr = y_edges.shape[0] - 1
    sx = math.sqrt(sxx)
    sy = math.sqrt(syy)
    r = sxy / (sx * sy)
    r = min(1.0, max(-1.0, r))
    for i in range(nr + 1):
        b = (y_edges[i] - my) / sy
        for j in range(nc + 1):
            corner[i * (nc + 1) + j] = _lower_cdf((x_edges[j] - mx) / sx, b, r)
    total = 0.0
    for i in range(nr):
        for j in range(nc):
            m = (
                corner[(i + 1) * (nc + 1) + j + 1]
                - corner[i * (nc + 1) + j + 1]
                - corner[(i + 1) * (nc + 1) + j]
                + corner[i * (nc + 1) + j]
            )
            if not m > 0.0:
                m = 0.0
            out[i * nc + j] = m
            total += m
    if total > 1e-300:
        inv = 1.0 / total
        for c in range(nr * nc):
            out[c] *= inv
    else:
        for c in range(nr * nc):
            out[c] = 0.0
        col = 0
        while col < nc - 1 and mx >= x_edges[col + 1]:
            col += 1
        row = 0
        while row < nr - 1 and my >= y_edges[row + 1]:
            row += 1
        out[row * nc + col] = 1.0
    return total


@njit(cache=True, nogil=True)
def _residual_cost(
    lm: NDArray[np.float64], b: NDArray[np.float64], idx: NDArray[np.intp], s: int, px: float, py: float, h: float
) -> float:  # pragma: no cover - compiled
    """``sum_j wrap(b_j - theta_j(p) + h)^2`` over the ``s`` seen landmarks ``idx``."""
    q = 0.0
    for t in range(s):
        j = idx[t]
        th = math.atan2(lm[j, 1] - py, lm[j, 0] - px)
        r = (b[t] - th + h + math.pi) % _TWO_PI - math.pi
        q += r * r
    return q


@njit(cache=True, nogil=True)
def _linear_world(
    lm: NDArray[np.float64], b: NDArray[np.float64], idx: NDArray[np.intp], s: int
) -> tuple[float, float, bool]:  # pragma: no cover - compiled
    """The least-squares intersection of the sight lines: ``(px, py, ok)`` (``ok`` false when they are parallel)."""
    n00 = n01 = n11 = r0 = r1 = 0.0
    for t in range(s):
        j = idx[t]
        sn = math.sin(b[t])
        cs = math.cos(b[t])
        a00, a01, a11 = sn * sn, -sn * cs, cs * cs
        n00 += a00
        n01 += a01
        n11 += a11
        r0 += a00 * lm[j, 0] + a01 * lm[j, 1]
        r1 += a01 * lm[j, 0] + a11 * lm[j, 1]
    det = n00 * n11 - n01 * n01
    tr = n00 + n11
    if not det > 1e-12 * tr * tr:
        return 0.0, 0.0, False
    return (n11 * r0 - n01 * r1) / det, (n00 * r1 - n01 * r0) / det, True


@njit(cache=True, nogil=True)
def _cholesky(M: NDArray[np.float64], n: int) -> bool:  # pragma: no cover - compiled
    """Overwrite the lower triangle of the symmetric ``n x n`` ``M`` with its Cholesky factor; false when ``M`` is
    not positive definite."""
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= M[j, k] * M[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        M[j, j] = d
        for i in range(j + 1, n):
            e = M[i, j]
            for k in range(j):
                e -= M[i, k] * M[j, k]
            M[i, j] = e / d
    return True


@njit(cache=True, nogil=True)
def _cholesky_solve(M: NDArray[np.float64], v: NDArray[np.float64], n: int) -> None:  # pragma: no cover - compiled
    """Solve ``M x = v`` in place (``x`` into ``v``) with the factor :func:`_cholesky` left in ``M``."""
    for i in range(n):
        e = v[i]
        for k in range(i):
            e -= M[i, k] * v[k]
        v[i] = e / M[i, i]
    for i in range(n - 1, -1, -1):
        e = v[i]
        for k in range(i + 1, n):
            e -= M[k, i] * v[k]
        v[i] = e / M[i, i]


@njit(cache=True, nogil=True)
def _heading_at(
    lm: NDArray[np.float64], b: NDArray[np.float64], idx: NDArray[np.intp], s: int, px: float, py: float
) -> float:  # pragma: no cover - compiled
    """The heading that best fits robot bearings ``b`` from ``p``: the circular mean of ``theta_j(p) - b_j``."""
    cs = sn = 0.0
    for t in range(s):
        j = idx[t]
        a = math.atan2(lm[j, 1] - py, lm[j, 0] - px) - b[t]
        cs += math.cos(a)
        sn += math.sin(a)
    return math.atan2(sn, cs)


@njit(cache=True, nogil=True)
def _linear_robot(
    lm: NDArray[np.float64], b: NDArray[np.float64], idx: NDArray[np.intp], s: int, M: NDArray[np.float64]
) -> tuple[float, float, float, bool]:  # pragma: no cover - compiled
    """The linear start of a robot-frame pose: ``(px, py, h, ok)`` (see the module docs; ``M`` 4 x 4 scratch)."""
    A = np.zeros((4, 4))
    for t in range(s):
        j = idx[t]
        sn = math.sin(b[t])
        cs = math.cos(b[t])
        row = (sn * lm[j, 0] - cs * lm[j, 1], cs * lm[j, 0] + sn * lm[j, 1], -sn, -cs)
        for u in range(4):
            for w in range(4):
                A[u, w] += row[u] * row[w]
    tr = A[0, 0] + A[1, 1] + A[2, 2] + A[3, 3]
    if not tr > 0.0:
        return 0.0, 0.0, 0.0, False
    for u in range(4):
        for w in range(4):
            M[u, w] = A[u, w]
        M[u, u] += 1e-13 * tr
    if not _cholesky(M, 4):
        return 0.0, 0.0, 0.0, False
    v = np.array([0.5, 0.5, 0.5, 0.5])
    for _ in range(INVERSE_ITER):  # inverse iteration towards the null vector
        _cholesky_solve(M, v, 4)
        nv = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3])
        if not nv > 0.0:
            return 0.0, 0.0, 0.0, False
        for u in range(4):
            v[u] /= nv
    norm = math.hypot(v[0], v[1])
    if not norm > 1e-12:
        return 0.0, 0.0, 0.0, False
    c, sh, ca, cb = v[0] / norm, v[1] / norm, v[2] / norm, v[3] / norm
    px = c * ca + sh * cb
    py = sh * ca - c * cb
    return px, py, _heading_at(lm, b, idx, s, px, py), True


@njit(cache=True, nogil=True)
def _information(
    lm: NDArray[np.float64], idx: NDArray[np.intp], s: int, px: float, py: float, robot: bool, H: NDArray[np.float64]
) -> None:  # pragma: no cover - compiled
    """Write ``J^T J`` (2 x 2, or 3 x 3 with the heading) of the bearing model at ``p`` into ``H``."""
    for u in range(3):
        for w in range(3):
            H[u, w] = 0.0
    for t in range(s):
        j = idx[t]
        dx = lm[j, 0] - px
        dy = lm[j, 1] - py
        d2 = dx * dx + dy * dy
        gx = dy / d2
        gy = -dx / d2
        H[0, 0] += gx * gx
        H[0, 1] += gx * gy
        H[1, 1] += gy * gy
        if robot:
            H[0, 2] -= gx
            H[1, 2] -= gy
            H[2, 2] += 1.0
    H[1, 0] = H[0, 1]
    H[2, 0] = H[0, 2]
    H[2, 1] = H[1, 2]


@njit(cache=True, nogil=True)
def _relative_det(
    H: NDArray[np.float64], n: int, lm: NDArray[np.float64], idx: NDArray[np.intp], s: int, px: float, py: float
) -> float:  # pragma: no cover - compiled
    """How far ``H`` is from singular, unit-free: ``det / (trace / n)^n`` (the product of its eigenvalues over their
    mean, in ``[0, 1]``), the heading first turned into metres at the mean distance of the seen landmarks."""
    if n == 2:
        tr = H[0, 0] + H[1, 1]
        return 4.0 * (H[0, 0] * H[1, 1] - H[0, 1] * H[0, 1]) / (tr * tr) if tr > 0.0 else 0.0
    dbar = 0.0
    for t in range(s):
        j = idx[t]
        dbar += math.hypot(lm[j, 0] - px, lm[j, 1] - py) / s
    a00, a01, a11 = H[0, 0], H[0, 1], H[1, 1]
    a02, a12, a22 = H[0, 2] / dbar, H[1, 2] / dbar, H[2, 2] / (dbar * dbar)
    det = a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)
    tr = (a00 + a11 + a22) / 3.0
    return det / (tr * tr * tr) if tr > 0.0 else 0.0


@njit(cache=True, nogil=True)
def _inverse(H: NDArray[np.float64], n: int, out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """``out = H^-1`` for a symmetric 2 x 2 or 3 x 3 ``H`` (cofactors)."""
    if n == 2:
        det = H[0, 0] * H[1, 1] - H[0, 1] * H[0, 1]
        out[0, 0] = H[1, 1] / det
        out[1, 1] = H[0, 0] / det
        out[0, 1] = out[1, 0] = -H[0, 1] / det
        return
    c00 = H[1, 1] * H[2, 2] - H[1, 2] * H[1, 2]
    c01 = H[0, 2] * H[1, 2] - H[0, 1] * H[2, 2]
    c02 = H[0, 1] * H[1, 2] - H[0, 2] * H[1, 1]
    c11 = H[0, 0] * H[2, 2] - H[0, 2] * H[0, 2]
    c12 = H[0, 2] * H[0, 1] - H[0, 0] * H[1, 2]
    c22 = H[0, 0] * H[1, 1] - H[0, 1] * H[0, 1]
    det = H[0, 0] * c00 + H[0, 1] * c01 + H[0, 2] * c02
    out[0, 0], out[0, 1], out[0, 2] = c00 / det, c01 / det, c02 / det
    out[1, 0], out[1, 1], out[1, 2] = c01 / det, c11 / det, c12 / det
    out[2, 0], out[2, 1], out[2, 2] = c02 / det, c12 / det, c22 / det


@njit(cache=True, nogil=True)
def solve_pose(
    lm: NDArray[np.float64],
    b: NDArray[np.float64],
    idx: NDArray[np.intp],
    s: int,
    robot: bool,
    H: NDArray[np.float64],
    C: NDArray[np.float64],
) -> tuple[float, float, float, float, bool]:  # pragma: no cover - compiled
    """The maximum-likelihood pose from the ``s`` seen bearings ``b`` of landmarks ``idx``.

    Returns ``(px, py, h, cost, ok)`` (``h`` = 0 in the world frame; ``cost`` the sum of
    squared wrapped residuals, rad²) and leaves ``(J^T J)^-1`` in ``C`` (2 x 2 or 3 x 3
    block; ``H`` the information ``J^T J``).  ``ok`` is false when the start fails or the
    pose is degenerate (relative determinant of ``J^T J`` below :data:`DEGENERATE`).
    """
    if robot:
        px, py, h, ok = _linear_robot(lm, b, idx, s, C)
    else:
        px, py, ok = _linear_world(lm, b, idx, s)
        h = 0.0
    if not ok:
        return px, py, h, math.inf, False
    return refine_pose(lm, b, idx, s, robot, px, py, h, H, C)


@njit(cache=True, nogil=True)
def refine_pose(
    lm: NDArray[np.float64],
    b: NDArray[np.float64],
    idx: NDArray[np.intp],
    s: int,
    robot: bool,
    px: float,
    py: float,
    h: float,
    H: NDArray[np.float64],
    C: NDArray[np.float64],
) -> tuple[float, float, float, float, bool]:  # pragma: no cover - compiled
    """Gauss-Newton from the pose ``(px, py, h)``; returns and leaves what :func:`solve_pose` does."""
    n = 3 if robot else 2
    cost = _residual_cost(lm, b, idx, s, px, py, h)
    g = np.zeros(3)
    for _ in range(MAX_ITER):
        _information(lm, idx, s, px, py, robot, H)
        for u in range(3):
            g[u] = 0.0
        for t in range(s):
            j = idx[t]
            dx = lm[j, 0] - px
            dy = lm[j, 1] - py
            d2 = dx * dx + dy * dy
            r = (b[t] - math.atan2(dy, dx) + h + math.pi) % _TWO_PI - math.pi
            g[0] += dy / d2 * r
            g[1] += -dx / d2 * r
            g[2] -= r
        if _relative_det(H, n, lm, idx, s, px, py) < DEGENERATE:
            return px, py, h, cost, False
        _inverse(H, n, C)
        step = np.zeros(3)
        for u in range(n):
            for w in range(n):
                step[u] += C[u, w] * g[w]
        near = math.inf
        for t in range(s):
            j = idx[t]
            near = min(near, math.hypot(lm[j, 0] - px, lm[j, 1] - py))
        longest = max(math.hypot(step[0], step[1]) / (STEP_SHARE * near), abs(step[2]) / 0.5)
        lam = 1.0 / longest if longest > 1.0 else 1.0
        moved = False
        for _half in range(20):
            nx, ny, nh = px + lam * step[0], py + lam * step[1], h + lam * step[2]
            new = _residual_cost(lm, b, idx, s, nx, ny, nh)
            if new <= cost:
                px, py, h, cost = nx, ny, nh, new
                moved = True
                break
            lam *= 0.5
        size = lam * max(abs(step[0]), abs(step[1]), abs(step[2]))
        if not moved or size < STEP_TOL:
            break
    _information(lm, idx, s, px, py, robot, H)
    if _relative_det(H, n, lm, idx, s, px, py) < DEGENERATE:
        return px, py, h, cost, False
    _inverse(H, n, C)
    return px, py, (h + math.pi) % _TWO_PI - math.pi, cost, True


@njit(cache=True, nogil=True)
def robust_pose(
    lm: NDArray[np.float64],
    b: NDArray[np.float64],
    idx: NDArray[np.intp],
    s: int,
    robot: bool,
    H: NDArray[np.float64],
    C: NDArray[np.float64],
    x_edges: NDArray[np.float64],
    y_edges: NDArray[np.float64],
    accept: float,
) -> tuple[float, float, float, float, bool]:  # pragma: no cover - compiled
    """:func:`solve_pose`, and when its answer is degenerate or costs more than ``accept`` (rad²), Gauss-Newton
    again from the :data:`RESTARTS` x :data:`RESTARTS` grid of points over the room (heading fitted to each): the
    cheapest non-degenerate pose wins.  The linear start can land far off (a noisy robot-frame vector near a
    wall), and Gauss-Newton from there can fall into another valley of the wrapped cost."""
    px, py, h, cost, ok = solve_pose(lm, b, idx, s, robot, H, C)
    if ok and cost <= accept:
        return px, py, h, cost, ok
    nc, nr = x_edges.shape[0] - 1, y_edges.shape[0] - 1
    x0, w = x_edges[0], x_edges[nc] - x_edges[0]
    y0, ht = y_edges[0], y_edges[nr] - y_edges[0]
    for u in range(RESTARTS):
        for v in range(RESTARTS):
            sx = x0 + w * (u + 0.5) / RESTARTS
            sy = y0 + ht * (v + 0.5) / RESTARTS
            sh = _heading_at(lm, b, idx, s, sx, sy) if robot else 0.0
            qx, qy, qh, qc, qok = refine_pose(lm, b, idx, s, robot, sx, sy, sh, H, C)
            if qok and (not ok or qc < cost):
                px, py, h, cost, ok = qx, qy, qh, qc, qok
    if ok:  # leave the winner's information and covariance in H and C
        _information(lm, idx, s, px, py, robot, H)
        _inverse(H, 3 if robot else 2, C)
    return px, py, h, cost, ok


@njit(_LOCATE_SIGNATURE, cache=True, nogil=True)
def locate_rows(
    floats: NDArray[np.float64],
    ints: NDArray[np.intp],
    raw: NDArray[np.float64],
    deg: NDArray[np.bool_],
    robot: bool,
    out: NDArray[np.float64],
) -> int:  # pragma: no cover - compiled; exercised through service.core.geometric.GeometricLocator
    """A geometric answer for each of ``B`` bearing vectors as sent; see the module docs.

    Args:
        floats, ints: the model (:func:`pack_model`).
        raw: ``(B, L)`` bearings, radians or degrees, NaN = unseen.
        deg: ``(B,)`` whether each row is in degrees (converted and wrapped as
            :func:`service.wire.to_radians`).
        robot: the bearings are robot-frame (x, y and heading are estimated).
        out: ``(B, K + EXTRA)`` written per row: the cell probabilities ``[:K]``, then
            at ``K +`` :data:`X`, :data:`Y` the position (m), :data:`SXX`, :data:`SXY`,
            :data:`SYY` its covariance (m²), :data:`HEADING` (rad, ``(-pi, pi]``; NaN in
            the world frame) and :data:`HEADING_VAR` (rad²), :data:`CELL` the 0-based
            most probable cell (-1: none), :data:`UNKNOWN` (1.0 / 0.0), :data:`REASON`
            (:data:`OK`, :data:`RESIDUALS`, :data:`TOO_FEW`, :data:`DEGENERATE_POSE`,
            :data:`NOT_FINITE`), :data:`D2` the normalised squared residuals,
            :data:`DOF` their degrees of freedom and :data:`SEEN` the landmarks used.

    Returns the number of rows with an infinite bearing (reason :data:`NOT_FINITE`).
    """
    L, nr, nc = ints[0], ints[1], ints[2]
    usable = ints[3 : 3 + L]
    sigma = floats[0]
    lm = floats[1 : 1 + 2 * L].reshape((L, 2))
    thresholds = floats[1 + 2 * L : 2 + 3 * L]
    o = 2 + 3 * L
    x_edges = floats[o : o + nc + 1]
    y_edges = floats[o + nc + 1 : o + nc + nr + 2]
    K = nr * nc
    var = sigma * sigma
    idx = np.empty(L, dtype=np.intp)
    b = np.empty(L)
    H = np.empty((3, 3))
    C = np.empty((4, 4))
    corner = np.empty((nr + 1) * (nc + 1))
    bad = 0
    need = 3 if robot else 2
    for i in range(raw.shape[0]):
        row = out[i]
        s = 0
        infinite = False
        for j in range(L):
            v = raw[i, j]
            if v != v:
                continue
            if v - v != 0.0:
                infinite = True
                continue
            if usable[j] == 0:
                continue
            if deg[i]:
                v = v * _DEG_TO_RAD
            b[s] = (v + math.pi) % _TWO_PI - math.pi
            idx[s] = j
            s += 1
        row[K + SEEN] = s
        row[K + HEADING] = math.nan
        row[K + HEADING_VAR] = math.nan
        if infinite or s < need:
            for k in range(K + X, K + UNKNOWN):
                row[k] = math.nan
            for k in range(K):
                row[k] = 1.0 / K
            row[K + CELL] = -1.0
            row[K + UNKNOWN] = 1.0
            row[K + REASON] = NOT_FINITE if infinite else TOO_FEW
            row[K + D2] = math.nan
            row[K + DOF] = max(s - need, 0)
            if infinite:
                bad += 1
            continue
        dof = s - need
        px, py, h, cost, ok = robust_pose(lm, b, idx, s, robot, H, C, x_edges, y_edges, var * thresholds[dof])
        row[K + DOF] = dof
        if not ok:
            for k in range(K):
                row[k] = 1.0 / K
            row[K + X] = px
            row[K + Y] = py
            row[K + SXX] = row[K + SXY] = row[K + SYY] = math.inf
            if robot:
                row[K + HEADING] = h
                row[K + HEADING_VAR] = math.inf
            row[K + CELL] = -1.0
            row[K + UNKNOWN] = 1.0
            row[K + REASON] = DEGENERATE_POSE
            row[K + D2] = cost / var
            continue
        sxx, sxy, syy = var * C[0, 0], var * C[0, 1], var * C[1, 1]
        row[K + X] = px
        row[K + Y] = py
        row[K + SXX] = sxx
        row[K + SXY] = sxy
        row[K + SYY] = syy
        if robot:
            row[K + HEADING] = -((-h + math.pi) % _TWO_PI - math.pi)  # (-pi, pi]
            row[K + HEADING_VAR] = var * C[2, 2]
        cell_masses(px, py, sxx, sxy, syy, x_edges, y_edges, corner, row[:K])
        top = 0
        for k in range(1, K):
            if row[k] > row[top]:
                top = k
        row[K + CELL] = top
        d2 = cost / var
        row[K + D2] = d2
        unknown = d2 > thresholds[dof]
        row[K + UNKNOWN] = 1.0 if unknown else 0.0
        row[K + REASON] = RESIDUALS if unknown else OK
    return bad
