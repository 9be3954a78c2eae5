"""The geometric measure's pose solver (numba): the start, Gauss-Newton to the maximum-likelihood pose, its
information and covariance, and the restarts of :func:`robust_pose`.

:mod:`service.core.geometric_kernel` calls it per row (steps 1-3 of its docs), and
:mod:`service.core.limits` with the true landmarks; both see the same compiled
functions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

_TWO_PI = 2.0 * math.pi

#: relative determinant of the information matrix (:func:`_relative_det`) below which a pose is not fixed
DEGENERATE = 1e-9
#: Gauss-Newton: most iterations, and the step (metres and radians) below which it has converged
MAX_ITER = 50
STEP_TOL = 1e-10
#: restarts per axis of :func:`robust_pose`
RESTARTS = 3
#: inverse-iteration steps of the robot-frame start
INVERSE_ITER = 12
#: a Gauss-Newton step moves at most this share of the distance to the nearest seen landmark (and 0.5 rad in heading)
STEP_SHARE = 0.5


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
        longest_step = max(abs(step[0]), abs(step[1]), abs(step[2]))
        for _half in range(20):
            if lam * longest_step < STEP_TOL:  # converged: a shorter step changes nothing that matters
                break
            nx, ny, nh = px + lam * step[0], py + lam * step[1], h + lam * step[2]
            new = _residual_cost(lm, b, idx, s, nx, ny, nh)
            if new <= cost:
                px, py, h, cost = nx, ny, nh, new
                moved = True
                break
            lam *= 0.5
        if not moved or lam * longest_step < STEP_TOL:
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
