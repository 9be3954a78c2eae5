"""Triangulation from a robot-frame survey whose headings are unknown: landmarks and headings together.

A survey robot may know where it is but not which way it faces.  Its bearings
are then robot-frame, ``b_ij = wrap(theta_j(p_i) - h_i) + noise``, with one unknown
heading per row.  Positions are known in the room frame, so nothing is left free
(no gauge), but the problem is not linear:

1. **Reference landmark by grid search.**  For a candidate position ``c`` of the
   landmark seen most often, every row seeing it gets ``h_i = atan2(c - p_i) - b_ir``;
   the other landmarks' bearings become world bearings and each is intersected
   linearly (:func:`service.core.triangulation._linear_point`); the candidate's cost is
   the robust mean of the resulting angular residuals.  A coarse grid over a box
   :data:`REACH` survey sizes around the surveyed area, then two finer grids around
   the best.
2. **Alternation.**  Headings as the circular mean of ``theta_j(p_i) - b_ij``, then
   every landmark triangulated from the world bearings they give, until the
   landmarks move less than a micrometre (at most :data:`MAX_ROUNDS` rounds).
3. **The fit** is :func:`service.core.triangulation.triangulate_all` of the final world
   bearings, its noise estimate corrected for the heading fitted to each row (a row
   seeing ``s`` landmarks keeps ``s - 1`` degrees of freedom).

Rows seeing fewer than 2 landmarks say nothing about a heading and are left out.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .angles import wrap
from .bearing_frames import choose_reference, to_world
from .errors import InvalidInputError
from .triangulation import SIGMA_FLOOR, Triangulation, triangulate_all

#: the grid search's box reaches this many survey sizes beyond the surveyed area on every side
REACH = 3.0
#: grid points per axis of each search level, and the levels
GRID = 41
LEVELS = 3
#: most alternation rounds
MAX_ROUNDS = 60
#: rows used by the grid search (evenly spaced; all rows are used afterwards)
SEARCH_ROWS = 400


def _headings(X: NDArray[np.float64], P: NDArray[np.float64], landmarks: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(m,)`` each row's best heading given the landmarks: the circular mean of ``theta_j(p_i) - b_ij``."""
    d = landmarks[None, :, :] - P[:, None, :]
    a = np.arctan2(d[..., 1], d[..., 0]) - X
    seen = np.isfinite(a)
    z = np.where(seen, np.exp(1j * np.where(seen, a, 0.0)), 0.0).sum(axis=1)
    return np.asarray(np.angle(z))


def _search_cost(
    c: NDArray[np.float64], X: NDArray[np.float64], P: NDArray[np.float64], ref: int
) -> NDArray[np.float64]:
    """The grid search's cost ``(C,)`` of candidate reference positions ``c`` ``(C, 2)``."""
    d = c[:, None, :] - P[None, :, :]  # (C, n, 2)
    h = np.arctan2(d[..., 1], d[..., 0]) - X[None, :, ref]  # (C, n)
    total = np.zeros(c.shape[0])
    for j in range(X.shape[1]):
        if j == ref:
            continue
        seen = np.isfinite(X[:, j])
        if seen.sum() < 3:
            continue
        w = X[None, seen, j] + h[:, seen]  # world bearings (C, n_j)
        p = P[seen]
        n0, n1 = -np.sin(w), np.cos(w)
        N00, N01, N11 = (n0 * n0).sum(1), (n0 * n1).sum(1), (n1 * n1).sum(1)
        e = n0 * p[None, :, 0] + n1 * p[None, :, 1]
        r0, r1 = (n0 * e).sum(1), (n1 * e).sum(1)
        det = N00 * N11 - N01**2
        det = np.where(det > 1e-12 * (N00 + N11) ** 2, det, np.nan)
        lx, ly = (N11 * r0 - N01 * r1) / det, (N00 * r1 - N01 * r0) / det
        theta = np.arctan2(ly[:, None] - p[None, :, 1], lx[:, None] - p[None, :, 0])
        r = wrap(w - theta)
        total += np.nan_to_num(np.mean(np.minimum(r**2, 0.05), axis=1), nan=0.05)
    return total


def triangulate_unknown_headings(
    X: NDArray[np.float64], positions: NDArray[np.float64]
) -> tuple[Triangulation, NDArray[np.float64]]:
    """Landmarks from robot-frame bearings ``X`` ``(m, L)`` (radians, NaN = unseen) at known ``positions``
    ``(m, 2)`` with unknown headings; see the module docs.

    Returns ``(triangulation, headings)``: the fit, and ``(m,)`` the headings found (radians, NaN for rows
    seeing fewer than 2 landmarks).  Raises :class:`InvalidInputError` (field ``bearings``) when no row sees 2
    landmarks.
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    P = np.asarray(positions, dtype=np.float64)
    if P.shape != (X.shape[0], 2) or not np.isfinite(P).all():
        raise InvalidInputError(f"positions must be ({X.shape[0]}, 2) finite metres", field="positions")
    rows = np.count_nonzero(np.isfinite(X), axis=1) >= 2
    if not rows.any():
        raise InvalidInputError("a survey without headings needs rows that see 2 landmarks", field="bearings")
    Xr, Pr = X[rows], P[rows]
    ref = choose_reference(Xr)
    has_ref = np.isfinite(Xr[:, ref])
    pick = np.flatnonzero(has_ref)
    pick = pick[np.linspace(0, pick.size - 1, min(SEARCH_ROWS, pick.size)).astype(np.intp)]
    lo, hi = Pr.min(axis=0), Pr.max(axis=0)
    size = float(max(np.max(hi - lo), 1e-3))
    centre, half = (lo + hi) / 2, (0.5 + REACH) * size
    best = centre
    for _ in range(LEVELS):
        u = np.linspace(-half, half, GRID)
        gx, gy = np.meshgrid(centre[0] + u, centre[1] + u)
        cand = np.column_stack((gx.ravel(), gy.ravel()))
        cost = _search_cost(cand, Xr[pick], Pr[pick], ref)
        best = cand[int(np.argmin(cost))]
        centre, half = best, 2.0 * half / (GRID - 1) * 2
    landmarks = np.full((X.shape[1], 2), np.nan)
    landmarks[ref] = best
    heading = np.where(has_ref, _headings(Xr[:, [ref]], Pr, best[None, :]), 0.0)
    for _ in range(MAX_ROUNDS):
        tri = triangulate_all(to_world(Xr, heading), Pr)
        new = tri.landmarks
        known = np.isfinite(new).all(axis=1)
        moved = float(np.max(np.abs(np.nan_to_num(new - landmarks, nan=1.0)))) if known.any() else 0.0
        landmarks = new
        heading = _headings(Xr[:, known], Pr, new[known])
        if moved < 1e-6:
            break
    tri = triangulate_all(to_world(Xr, heading), Pr)
    # each row's fitted heading takes one degree of freedom from its s residuals
    s = np.count_nonzero(np.isfinite(Xr) & tri.usable[None, :], axis=1)
    keep = s >= 2
    factor = math.sqrt(float(np.sum(s[keep])) / float(np.sum(s[keep] - 1))) if keep.any() else 1.0
    sigma = max(tri.sigma * factor, SIGMA_FLOOR) if tri.sigma > SIGMA_FLOOR else tri.sigma
    scale = (sigma / tri.sigma) ** 2
    out = Triangulation(tri.landmarks, tri.covariances * scale, tri.usable, sigma, tri.fits, tri.why)
    headings = np.full(X.shape[0], np.nan)
    headings[rows] = -wrap(-heading)
    return out, headings
