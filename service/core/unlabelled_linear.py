"""The linear start of structure from bearings: landmarks and robot positions from unlabelled bearings alone.

World frame.  A world-frame bearing ``b_ij`` from robot position ``p_i`` to a
static point landmark ``l_j`` says that ``l_j - p_i`` is parallel to
``(cos b_ij, sin b_ij)``: with the unit normal ``n_ij = (-sin b_ij, cos b_ij)``,
``n_ij . (l_j - p_i) = 0``.  That is linear in every unknown position at once,
so the landmarks and the path are fixed up to what leaves every such line in
place: a translation and a scale (the bearings fix the rotation and the
handedness).  :func:`linear_world_start` solves it:

1. **Robot positions eliminated in closed form.**  For given landmarks each
   ``p_i`` is the weighted least-squares point of its sight lines,
   ``p_i = A_i^-1 sum_j w_ij n_ij n_ij^T l_j`` with ``A_i = sum_j w_ij n_ij n_ij^T``;
   put back, the cost is a quadratic form ``l^T M l`` in the ``2L`` landmark
   coordinates alone, ``M = sum_i (D_i - C_i^T A_i^-1 C_i)``.
2. **An eigenproblem.**  ``M`` vanishes on the two translations; the landmarks
   are the eigenvector of the smallest eigenvalue of ``M`` restricted to the
   complement of the translations (``2L x 2L``: 8 x 8 for four landmarks), which
   fixes the scale to ``|l| = 1``.  The sign (``l`` or ``-l``, a half-turn, which
   the sight lines cannot see) is the one that points the bearings at the
   landmarks, not away from them.
3. **Reweighting to angles.**  A line's residual is a distance in metres; the
   angular residual is that over the range, so a few passes reweight every line
   by ``1 / |l_j - p_i|^2`` (and drop a Cauchy weight on gross outliers).

Rows that see fewer than two landmarks say nothing about a position and are
left out (their positions come back NaN).  Time order is never used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .angles import wrap
from .errors import InvalidInputError

#: reweighting passes of :func:`linear_world_start`
PASSES = 4
#: a row's 2 x 2 line matrix below this share of its trace squared counts as parallel lines (no position)
PARALLEL = 1e-10


@dataclass(frozen=True)
class LinearStart:
    """The linear solution, up to a translation and a positive scale.

    Attributes (``m`` rows, ``L`` landmarks):
        landmarks: ``(L, 2)`` positions in the solution's own frame (centred, ``|l| = 1``; NaN for a landmark
            seen by no usable row).
        positions: ``(m, 2)`` each row's position in the same frame (NaN for rows seeing fewer than 2 landmarks,
            or whose lines are parallel).
        eigenvalues: ``(3,)`` the smallest eigenvalues of the reduced problem: a clear gap between the first and
            the second says the shape is determined.
    """

    landmarks: NDArray[np.float64]
    positions: NDArray[np.float64]
    eigenvalues: NDArray[np.float64]


def normals(X: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(m, L, 2)`` the unit normals ``(-sin b, cos b)`` of world bearings ``X`` ``(m, L)`` (0 where unseen)."""
    seen = np.isfinite(X)
    b = np.where(seen, X, 0.0)
    n = np.stack((-np.sin(b), np.cos(b)), axis=2)
    return np.where(seen[..., None], n, 0.0)


def line_points(n: NDArray[np.float64], w: NDArray[np.float64], lm: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(m, 2)`` each row's least-squares point of its sight lines ``n_ij . (l_j - p) = 0`` with weights ``w``
    ``(m, L)`` (0 = unseen) and landmarks ``lm`` ``(L, 2)``; NaN where the lines are parallel."""
    A = np.einsum("ij,ijk,ijl->ikl", w, n, n)
    rhs = np.einsum("ij,ijk,ijl,jl->ik", w, n, n, np.nan_to_num(lm))
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] ** 2
    ok = det > PARALLEL * (A[:, 0, 0] + A[:, 1, 1]) ** 2
    safe = np.where(ok, det, 1.0)
    px = (A[:, 1, 1] * rhs[:, 0] - A[:, 0, 1] * rhs[:, 1]) / safe
    py = (A[:, 0, 0] * rhs[:, 1] - A[:, 0, 1] * rhs[:, 0]) / safe
    return np.where(ok[:, None], np.column_stack((px, py)), np.nan)


def _reduced_matrix(n: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """``M`` ``(2L, 2L)``: the lines' weighted squared residuals with every row's position eliminated."""
    L = n.shape[1]
    nn = np.einsum("ij,ijk,ijl->ijkl", w, n, n)  # (m, L, 2, 2): w n n^T per sighting
    A = nn.sum(axis=1)
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] ** 2
    ok = det > PARALLEL * (A[:, 0, 0] + A[:, 1, 1]) ** 2
    inv = np.zeros_like(A)
    safe = np.where(ok, det, 1.0)
    inv[:, 0, 0], inv[:, 1, 1] = A[:, 1, 1] / safe, A[:, 0, 0] / safe
    inv[:, 0, 1] = inv[:, 1, 0] = -A[:, 0, 1] / safe
    nn = np.where(ok[:, None, None, None], nn, 0.0)
    M = np.zeros((2 * L, 2 * L))
    D = nn.sum(axis=0)  # (L, 2, 2)
    for j in range(L):
        M[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] = D[j]
    # C_i = [nn_i1 ... nn_iL] (2 x 2L); C^T A^-1 C block (j, k) = nn_ij^T A^-1 nn_ik
    left = np.einsum("ijlk,ilm->ijkm", nn, inv)  # nn_ij^T A^-1  (m, L, 2, 2)
    cross = np.einsum("ijkm,ilmn->jlkn", left, nn)  # (L, L, 2, 2)
    M -= cross.transpose(0, 2, 1, 3).reshape(2 * L, 2 * L)
    return 0.5 * (M + M.T)


def _smallest_shape(
    M: NDArray[np.float64], known: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The unit landmark vector ``(2L,)`` minimising ``l^T M l`` orthogonal to the translations, over the
    ``known`` landmarks only (the others 0); and the three smallest reduced eigenvalues."""
    idx = np.flatnonzero(np.repeat(known, 2))
    Mk = M[np.ix_(idx, idx)]
    k = idx.size // 2
    T = np.zeros((2 * k, 2))
    T[0::2, 0] = T[1::2, 1] = 1.0 / math.sqrt(k)
    Q, _ = np.linalg.qr(np.column_stack((T, np.eye(2 * k))))
    B = Q[:, 2 : 2 * k]  # orthonormal basis of the complement of the translations
    vals, vecs = np.linalg.eigh(B.T @ Mk @ B)
    out = np.zeros(M.shape[0])
    out[idx] = B @ vecs[:, 0]
    return out, vals[:3]


def linear_world_start(X: np.ndarray, *, passes: int = PASSES) -> LinearStart:
    """Landmarks and positions from world bearings ``X`` ``(m, L)`` (radians, NaN = unseen), up to a translation
    and a positive scale; see the module docs.

    Raises :class:`InvalidInputError` (field ``bearings``) with fewer than 3 landmarks seen by rows that see
    two, or fewer rows than it takes to fix them.
    """
    Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
    if np.isinf(Xa).any():
        raise InvalidInputError("bearings must be finite (use NaN for an unseen landmark)", field="bearings")
    L = Xa.shape[1]
    seen = np.isfinite(Xa)
    rows = np.count_nonzero(seen, axis=1) >= 2
    known = np.count_nonzero(seen[rows], axis=0) >= 2
    # each row fixes its own 2 coordinates and adds (sightings - 2) equations on the 2k - 3 shape unknowns
    surplus = int(np.sum(np.maximum(np.count_nonzero(seen[rows][:, known], axis=1) - 2, 0)))
    k = int(known.sum())
    if k < 3 or surplus < 2 * k - 3:
        raise InvalidInputError(
            f"{k} landmarks seen by rows that see two, {surplus} spare sightings: structure from bearings needs "
            "at least 3 landmarks and more sightings than unknowns",
            field="bearings",
        )
    n = normals(np.where(rows[:, None] & known[None, :], Xa, np.nan))
    w = (np.isfinite(Xa) & rows[:, None] & known[None, :]).astype(np.float64)
    base = w.copy()
    lm = np.full((L, 2), np.nan)
    vals = np.zeros(3)
    for _ in range(max(passes, 1)):
        vec, vals = _smallest_shape(_reduced_matrix(n, w), known)
        lm = vec.reshape(L, 2)
        P = line_points(n, w, lm)
        if _pointing(Xa, P, lm, base) < 0:  # the sight lines cannot tell l from -l: the bearings can
            lm, P = -lm, -P
        d = lm[None, :, :] - P[:, None, :]
        r2 = np.sum(d**2, axis=2)
        resid = wrap(np.where(base > 0, Xa, 0.0) - np.arctan2(d[..., 1], d[..., 0]))
        scale = 1.4826 * float(np.nanmedian(np.abs(resid[base > 0]))) + 1e-12
        cauchy = 1.0 / (1.0 + (resid / (2.385 * scale)) ** 2)
        w = np.where((base > 0) & np.isfinite(r2) & (r2 > 0), base * cauchy / np.where(r2 > 0, r2, 1.0), 0.0)
    lm = np.where(known[:, None], lm, np.nan)
    P = line_points(n, w, np.nan_to_num(lm))
    P[~rows] = np.nan
    return LinearStart(lm, P, np.asarray(vals, dtype=np.float64))


def _pointing(X: NDArray[np.float64], P: NDArray[np.float64], lm: NDArray[np.float64], w: NDArray[np.float64]) -> float:
    """The mean cosine between each bearing and the direction from its row's position to the landmark: near +1
    when the solution points the bearings at the landmarks, near -1 for its half-turn."""
    d = lm[None, :, :] - P[:, None, :]
    c = np.cos(np.where(w > 0, X, 0.0) - np.arctan2(d[..., 1], d[..., 0]))
    ok = (w > 0) & np.isfinite(c)
    return float(np.mean(c[ok])) if ok.any() else 1.0
