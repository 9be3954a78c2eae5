"""Bundle adjustment of unlabelled bearings: landmarks, robot positions (and headings) over the angular residuals.

The linear starts (:mod:`service.core.unlabelled_linear`, :mod:`service.core.unlabelled_robot`)
minimise algebraic errors of sight lines; this refines every unknown at once on
what the camera measures, the wrapped angular residual of each sighting,

    r_ij = wrap(b_ij + h_i - atan2(l_j - p_i)),

(``h_i = 0`` for world-frame bearings; one heading per row for robot-frame ones),
with soft Cauchy weights (IRLS, :data:`CAUCHY_C` robust scales of the residual
studentized in its row, :meth:`Problem.leverage`) so a gross outlier stops
counting.  Rows are independent given the landmarks: time order is not used here
(a smooth-motion prior tied into this adjustment biased the scale: with the step
length known and the prior's spread set to the walk's true one, the map came out
7 % too large in the paper room at 2 degrees, because the prior straightens the
path while the step length keeps it as long; the walk's time order is used
afterwards instead, :mod:`service.core.unlabelled_path`).

What the bearings cannot see is held by gauge residuals that change nothing
else (:func:`gauge_residuals`): the landmarks' centroid (translation), their
spread (scale) and, in the robot frame, their mean rotation about the centroid.
Levenberg-Marquardt on the normal equations, each row's pose (``x, y`` and the
heading) eliminated first (its block is block diagonal: one banded Cholesky
factorisation), then the ``2L x 2L`` Schur complement of the landmarks: a step
for 5,000 rows takes a few tens of milliseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.linalg import cho_solve_banded, cholesky_banded

from .angles import wrap
from .triangulation import MAD_SCALE, SIGMA_FLOOR

#: weight of the gauge residuals (they touch only directions the bearings cannot see)
GAUGE_WEIGHT = 1e3
#: Levenberg-Marquardt iterations per round, at most
MAX_ITER = 40
#: rounds of re-estimating the noise scale from the fit
ROUNDS = 3
#: a round ends when an iteration lowers the cost by less than this share
TOLERANCE = 1e-8
#: Cauchy tuning, in robust scales of the studentized residuals.  Soft on purpose: a row's pose has only a
#: few spare degrees of freedom (2 of 4 bearings in the world frame), and at the usual 2.385 a weakly fixed
#: row slides into a pose that fits three bearings and drops the fourth (paper room, 2 deg, 5,000 rows: the
#: worst row 1.9 m off, path RMSE 0.29 m against 0.215 m unweighted); at 8 the fit equals least squares on
#: normal noise and a gross outlier (a wrong landmark, 30 scales off) still weighs under 0.07
CAUCHY_C = 8.0


@dataclass(frozen=True)
class Bundle:
    """The adjusted unknowns, in the start's frame (scale, translation and, robot frame, rotation held there).

    Attributes (``m`` rows, ``L`` landmarks):
        landmarks: ``(L, 2)`` (NaN where not estimated).
        positions: ``(m, 2)`` (NaN for rows left out: fewer than 2 landmarks seen, 3 in the robot frame).
        headings: ``(m,)`` radians, world frame (0 for world-frame bearings, NaN for rows left out).
        residuals: ``(m, L)`` wrapped angular residuals, radians (NaN where unseen or left out).
        weights: ``(m, L)`` the final robust weights of the sightings (0 where unseen).
        sigma: the robust scale (MAD) of the studentized residuals (each over ``sqrt(1 - leverage)``,
            :meth:`Problem.leverage`), radians: the bearing noise's std when the noise is normal.
        information: ``(2L, 2L)`` the landmarks' information with every row's pose eliminated (Schur
            complement), rad⁻² per unit² (``sigma^-2`` times the weighted ``J^T J``).
        row_covariances: ``(m, 2, 2)`` each row's position covariance from its own bearings with the landmarks
            fixed (``sigma^2 (J^T W J)^-1``, the heading marginalised; NaN for rows left out), unit².
        iterations: Levenberg-Marquardt iterations taken.
    """

    landmarks: NDArray[np.float64]
    positions: NDArray[np.float64]
    headings: NDArray[np.float64]
    residuals: NDArray[np.float64]
    weights: NDArray[np.float64]
    sigma: float
    information: NDArray[np.float64]
    row_covariances: NDArray[np.float64]
    iterations: int


class Problem:
    """The unknowns' layout, ``[landmarks (2k) | pose of row 0 | pose of row 1 | ...]`` with a pose ``(x, y)``
    or ``(x, y, h)``, and the residuals with their sparse Jacobian.

    Args:
        X: ``(m, L)`` bearings, radians, NaN = unseen (world frame, or robot frame with ``robot``).
        rows: the rows adjusted.
        known: ``(L,)`` the landmarks adjusted.
        robot: one heading per row.
        start: ``(k, 2)`` the known landmarks' start (the gauge residuals hold its centroid, spread, rotation).
    """

    def __init__(
        self,
        X: NDArray[np.float64],
        rows: NDArray[np.int64],
        known: NDArray[np.bool_],
        robot: bool,
        start: NDArray[np.float64],
    ) -> None:
        self.robot = robot
        self.rows = rows
        self.npose = 3 if robot else 2
        self.lm_index = np.full(X.shape[1], -1, dtype=np.int64)
        self.lm_index[known] = np.arange(int(known.sum()))
        self.k, self.n = int(known.sum()), int(rows.size)
        self.si, self.sj = np.nonzero(np.isfinite(X[rows]) & known[None, :])  # sightings: local row, landmark
        self.b = X[rows][self.si, self.sj]
        self.start = start

    @property
    def n_vars(self) -> int:
        """Number of unknowns."""
        return 2 * self.k + self.npose * self.n

    def split(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``(landmarks (k, 2), positions (n, 2), headings (n,))`` of the unknowns ``x``."""
        lm = x[: 2 * self.k].reshape(self.k, 2)
        pose = x[2 * self.k :].reshape(self.n, self.npose)
        return lm, pose[:, :2], pose[:, 2] if self.robot else np.zeros(self.n)

    def pose_column(self, local: NDArray[np.int64], axis: int) -> NDArray[np.int64]:
        """Columns of axis ``axis`` (0: x, 1: y, 2: heading) of the poses of local rows ``local``."""
        return np.asarray(2 * self.k + self.npose * local + axis, dtype=np.int64)

    def bearing_residuals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(n_sightings,)`` wrapped angular residuals at ``x``."""
        lm, P, h = self.split(x)
        d = lm[self.lm_index[self.sj]] - P[self.si]
        return wrap(self.b + h[self.si] - np.arctan2(d[:, 1], d[:, 0]))

    def pose_gradients(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(d r / d l (s, 2), d r / d pose (s, npose))`` of every sighting's residual at ``x``."""
        lm, P, _ = self.split(x)
        d = lm[self.lm_index[self.sj]] - P[self.si]
        q = np.maximum(np.sum(d**2, axis=1), 1e-300)
        g = np.column_stack((d[:, 1] / q, -d[:, 0] / q))
        gp = np.column_stack((-g, np.ones(q.size))) if self.robot else -g
        return g, gp

    def pose_information(self, gp: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(n, npose, npose)`` each row's ``sum_j w_j g_j g_j^T`` over its sightings' pose gradients ``gp``."""
        H = np.zeros((self.n, self.npose, self.npose))
        np.add.at(H, self.si, w[:, None, None] * gp[:, :, None] * gp[:, None, :])
        return H

    def leverage(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(n_sightings,)`` each sighting's leverage in its own row's pose (``x, y`` and the heading) fitted
        from that row's bearings, in ``[0, 0.95]``.  A residual over ``sqrt(1 - leverage)`` has the noise's
        spread: a row seeing 4 landmarks keeps 2 of its 4 residuals' degrees of freedom in the world frame."""
        _, gp = self.pose_gradients(x)
        H = self.pose_information(gp, np.ones(gp.shape[0]))
        H += 1e-12 * np.maximum(np.einsum("ijj->i", H), 1e-300)[:, None, None] * np.eye(self.npose)
        lev = np.einsum("sa,sab,sb->s", gp, np.linalg.inv(H)[self.si], gp)
        return np.asarray(np.clip(lev, 0.0, 0.95))

    def residuals(
        self, x: NDArray[np.float64], sigma: float, jacobian: bool
    ) -> tuple[list[NDArray[np.float64]], sp.csr_matrix | None]:
        """The residual groups ``[bearings / sigma, gauge]`` and (``jacobian``) the stacked Jacobian."""
        k = self.k
        lm, _, _ = self.split(x)
        r = self.bearing_residuals(x) / sigma
        gauge, grad = gauge_residuals(lm, self.start, robot=self.robot)
        if not jacobian:
            return [r, gauge], None
        g, gp = self.pose_gradients(x)
        e = np.arange(r.size)
        li = self.lm_index[self.sj]
        entries = [(e, 2 * li, g[:, 0] / sigma), (e, 2 * li + 1, g[:, 1] / sigma)]
        entries += [(e, self.pose_column(self.si, a), gp[:, a] / sigma) for a in range(self.npose)]
        entries += [(np.full(2 * k, r.size + i), np.arange(2 * k), row) for i, row in enumerate(grad)]
        J = sp.csr_matrix(
            (
                np.concatenate([v for _, _, v in entries]),
                (np.concatenate([a for a, _, _ in entries]), np.concatenate([c for _, c, _ in entries])),
            ),
            shape=(r.size + gauge.size, self.n_vars),
        )
        return [r, gauge], J


def gauge_residuals(
    lm: NDArray[np.float64], start: NDArray[np.float64], *, robot: bool
) -> tuple[NDArray[np.float64], list[NDArray[np.float64]]]:
    """The gauge residuals of landmarks ``lm`` ``(k, 2)`` against their ``start`` ``(k, 2)`` and their gradients
    ``(2k,)`` each: the centroid (2), the spread and (``robot``) the mean rotation about the centroid."""
    k = lm.shape[0]
    c0 = start.mean(axis=0)
    rel0 = start - c0
    spread0 = max(float(np.sum(rel0**2)), 1e-300)
    centre = lm.mean(axis=0)
    rel = lm - centre
    values = [GAUGE_WEIGHT * (centre[0] - c0[0]), GAUGE_WEIGHT * (centre[1] - c0[1])]
    grads = []
    for axis in (0, 1):
        g = np.zeros(2 * k)
        g[axis::2] = GAUGE_WEIGHT / k
        grads.append(g)
    values.append(GAUGE_WEIGHT * (float(np.sum(rel**2)) - spread0) / spread0)
    grads.append(GAUGE_WEIGHT * 2.0 * rel.ravel() / spread0)
    if robot:
        values.append(GAUGE_WEIGHT * float(np.sum(rel0[:, 0] * rel[:, 1] - rel0[:, 1] * rel[:, 0])) / spread0)
        grads.append(GAUGE_WEIGHT * np.column_stack((-rel0[:, 1], rel0[:, 0])).ravel() / spread0)
    return np.array(values), grads


def _cauchy_weights(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cauchy IRLS weights of residuals already divided by their scale."""
    return np.asarray(1.0 / (1.0 + (r / CAUCHY_C) ** 2))


def _cost(groups: list[NDArray[np.float64]], room: NDArray[np.float64]) -> float:
    """Cauchy cost of the bearings (studentized by ``room`` = ``sqrt(1 - leverage)`` ``(n_sightings,)`` and
    scaled back by ``room^2``, so the IRLS weight is the Cauchy weight of the studentized residual) plus the
    gauge's plain squares."""
    t = groups[0] / room
    return float(np.sum(room**2 * 0.5 * CAUCHY_C**2 * np.log1p((t / CAUCHY_C) ** 2))) + 0.5 * float(
        np.sum(groups[1] ** 2)
    )


def mad(r: NDArray[np.float64]) -> float:
    """The normal-consistent median absolute deviation of ``r`` about 0 (NaN for none)."""
    return MAD_SCALE * float(np.median(np.abs(r))) if r.size else math.nan


def adjust(
    X: NDArray[np.float64],
    landmarks: NDArray[np.float64],
    positions: NDArray[np.float64],
    *,
    headings: NDArray[np.float64] | None = None,
) -> Bundle:
    """Adjust landmarks ``(L, 2)``, positions ``(m, 2)`` and (robot frame: with start ``headings`` ``(m,)``)
    headings to bearings ``X`` ``(m, L)`` (radians, NaN = unseen); see the module docs.  Rows seeing fewer than 2
    (robot frame: 3) of the landmarks with a start, or without a start position, are left out."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    m, L = X.shape
    robot = headings is not None
    known: NDArray[np.bool_] = np.asarray(np.isfinite(landmarks).all(axis=1))
    need = 3 if robot else 2
    usable = (np.count_nonzero(np.isfinite(X) & known[None, :], axis=1) >= need) & np.isfinite(positions).all(axis=1)
    if robot:
        usable &= np.isfinite(np.asarray(headings, dtype=np.float64))
    rows = np.flatnonzero(usable)
    lm0 = landmarks[known]
    prob = Problem(X, rows, known, robot, lm0)
    pose0 = np.column_stack((positions[rows], *([np.asarray(headings)[rows]] if robot else [])))
    x, sigma, iterations = _solve(prob, np.concatenate((lm0.ravel(), pose0.ravel())))
    return _result(prob, x, sigma, iterations, m, L)


def _solve(prob: Problem, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], float, int]:
    """Levenberg-Marquardt with IRLS weights, re-estimating the noise scale between rounds;
    ``(x, noise scale, iterations)``."""
    room = np.sqrt(1.0 - prob.leverage(x))
    sigma = max(mad(prob.bearing_residuals(x) / room), SIGMA_FLOOR)
    iterations = 0
    lam = 1e-4
    for _round in range(ROUNDS):
        for _ in range(MAX_ITER):
            groups, J = prob.residuals(x, sigma, True)
            assert J is not None
            w = np.concatenate((_cauchy_weights(groups[0] / room), np.ones(groups[1].size)))
            r = np.concatenate(groups)
            H = (J.T @ J.multiply(w[:, None]).tocsr()).tocsr()
            grad = np.asarray(J.T @ (w * r)).ravel()
            cost = new = _cost(groups, room)
            improved = False
            for _try in range(10):
                cand = x + _damped_step(H, grad, lam, prob)
                finite = bool(np.all(np.isfinite(cand)))
                new = _cost(prob.residuals(cand, sigma, False)[0], room) if finite else math.inf
                if new < cost:
                    x, lam, improved = cand, max(lam / 5, 1e-9), True
                    break
                lam *= 10
            iterations += 1
            if not improved or cost - new < TOLERANCE * cost:
                break
        room = np.sqrt(1.0 - prob.leverage(x))
        sigma = max(mad(prob.bearing_residuals(x) / room), SIGMA_FLOOR)
    return x, sigma, iterations


def _damped_step(H: sp.csr_matrix, grad: NDArray[np.float64], lam: float, prob: Problem) -> NDArray[np.float64]:
    """The Levenberg-Marquardt step ``-(H + lam diag H)^-1 grad``: the poses' block-diagonal block eliminated
    first (banded Cholesky), the landmarks' small dense Schur complement solved, the poses back-substituted."""
    nl = 2 * prob.k
    diag = H.diagonal()
    damp = lam * diag + 1e-12 * max(float(diag.max()), 1.0)
    Hll = H[:nl, :nl].toarray() + np.diag(damp[:nl])
    Hlp = H[:nl, nl:].toarray()
    Hpp = H[nl:, nl:].tocoo()
    u = prob.npose - 1
    ab = np.zeros((u + 1, Hpp.shape[0]))
    upper = Hpp.col >= Hpp.row
    ab[u + Hpp.row[upper] - Hpp.col[upper], Hpp.col[upper]] = Hpp.data[upper]
    ab[u] += damp[nl:]
    chol = cholesky_banded(ab)
    gl, gp = grad[:nl], grad[nl:]
    Y = cho_solve_banded((chol, False), np.column_stack((Hlp.T, gp)))
    S = Hll - Hlp @ Y[:, :nl]
    dl = np.linalg.solve(S, -(gl - Hlp @ Y[:, nl]))
    dp = -Y[:, nl] - Y[:, :nl] @ dl
    return np.concatenate((dl, dp))


def _result(prob: Problem, x: NDArray[np.float64], sigma: float, iterations: int, m: int, L: int) -> Bundle:
    lm, P, h = prob.split(x)
    landmarks = np.full((L, 2), np.nan)
    landmarks[prob.lm_index >= 0] = lm
    positions = np.full((m, 2), np.nan)
    positions[prob.rows] = P
    headings = np.full(m, np.nan)
    headings[prob.rows] = h
    r = prob.bearing_residuals(x)
    residuals = np.full((m, L), np.nan)
    residuals[prob.rows[prob.si], prob.sj] = r
    w = _cauchy_weights(r / sigma / np.sqrt(1.0 - prob.leverage(x)))
    weights = np.zeros((m, L))
    weights[prob.rows[prob.si], prob.sj] = w
    info, cov = _information(prob, x, w, L, sigma)
    row_cov = np.full((m, 2, 2), np.nan)
    row_cov[prob.rows] = cov
    return Bundle(landmarks, positions, headings, residuals, weights, sigma, info, row_cov, iterations)


def _information(
    prob: Problem, x: NDArray[np.float64], w: NDArray[np.float64], L: int, sigma: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``((2L, 2L), (n, 2, 2))``: the landmarks' information (robust weights ``w`` per sighting) with every
    row's pose eliminated, ``sigma^-2 sum_i (H_ll,i - H_lp,i H_pp,i^-1 H_pl,i)``, and each row's position
    covariance ``sigma^2 [H_pp,i^-1]_xy``; rows whose pose their bearings do not fix add nothing (their
    covariance is ``inf``)."""
    g, gp = prob.pose_gradients(x)
    k, npose = prob.k, prob.npose
    li = prob.lm_index[prob.sj]
    Hpp = prob.pose_information(gp, w)
    trace = np.maximum(np.einsum("ijj->i", Hpp), 1e-300)
    fixed = np.linalg.det(Hpp) > 1e-9 * trace**npose
    inv = np.zeros_like(Hpp)
    inv[fixed] = np.linalg.inv(Hpp[fixed])
    cov = np.where(fixed[:, None, None], sigma**2 * inv[:, :2, :2], np.inf)
    w = w * fixed[prob.si]
    info = np.zeros((2 * k, 2 * k))
    for j in range(k):
        sel = li == j
        info[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] = np.einsum("s,sa,sb->ab", w[sel], g[sel], g[sel])
    Hpl = np.zeros((prob.n, npose, 2 * k))
    for a in range(2):
        for b in range(npose):
            np.add.at(Hpl[:, b, :], (prob.si, 2 * li + a), w * g[:, a] * gp[:, b])
    info -= np.einsum("iak,iab,ibl->kl", Hpl, inv, Hpl)
    full = np.zeros((2 * L, 2 * L))
    idx = np.flatnonzero(np.repeat(prob.lm_index >= 0, 2))
    full[np.ix_(idx, idx)] = 0.5 * (info + info.T) / sigma**2
    return full, cov
