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
   determinant over its mean eigenvalue's power is below
   :data:`~service.core.pose_kernel.DEGENERATE`) is *degenerate*.  Steps 1-3 are
   :mod:`service.core.pose_kernel`'s.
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

from .pose_kernel import robust_pose

_TWO_PI = 2.0 * math.pi
_DEG_TO_RAD = math.pi / 180.0
_SQRT2 = math.sqrt(2.0)

#: standardised distance beyond which a grid corner's normal CDF is taken as 0 or 1 in that coordinate
CDF_CUT = 9.0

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
