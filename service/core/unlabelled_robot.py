"""The algebraic start of structure from robot-frame bearings: landmarks, positions and headings, no compass.

A robot-frame bearing is counter-clockwise from the robot's unknown heading
``h_i``: the world bearing is ``b_ij + h_i``.  With ``n_ij = (-sin b_ij, cos b_ij)``
the sight line says ``n_ij . R(-h_i) (l_j - p_i) = 0``, that is

    c_i (n_ij . l_j) + s_i (n_ij x l_j) - n_ij . u_i = 0,   (c_i, s_i) = (cos h_i, sin h_i), u_i = R(-h_i) p_i,

linear in a row's four unknowns ``z_i = (c_i, s_i, u_i)``: the ``s x 4`` matrix
``A_i(l)`` of a row seeing ``s`` landmarks has a null vector, so each of its
``4 x 4`` minors vanishes.  Expanded along its first two columns a minor is a sum
over pairs of landmarks ``j < k`` of ``l_j^T B_jk l_k`` with ``B_jk = n_j m_k^T - m_j
n_k^T`` (``m = (-n_y, n_x)``) times the ``2 x 2`` minor of the constant columns:
bilinear in pairs of landmarks, no square of one.  Bearings leave a translation,
a rotation and a scale free (no compass), so two landmarks are pinned, ``l_g1 =
(0, 0)`` and ``l_g2 = (1, 0)``: every minor is then *linear* in the monomials
``l_u[a]`` and ``l_u[a] l_v[b]`` (``u < v``) of the other landmarks, and the
least-squares null vector of all rows' minors (each normalised) gives them up
to the exact null directions the expansion's identities add whatever the data
(found as singular values below :data:`STRUCTURAL`): the map is the point whose
monomials ``(y, y y)`` lie in the span of the null vectors, found by least squares
from :data:`STARTS` seeded random starts; of the best distinct candidates (no two
landmarks at one point), the one whose poses leave the smallest angular
residuals wins (:func:`robot_start`).  Each row's pose is then the null vector of its
``A_i(l)``: ``h_i`` from ``(c_i, s_i)``, ``p_i = R(h_i) u_i``, the sign (a half-turn
of the heading, which the sight lines cannot see) the one that points the
bearings at the landmarks.

Needs at least 4 landmarks: three bearings give a row's three unknowns and
nothing on the map.  Rows seeing 4 or more landmarks feed the start; rows
seeing 3 get a pose.  Time order is never used.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from .angles import wrap
from .errors import InvalidInputError
from .unlabelled_linear import normals

#: at most this many rows feed the minors (evenly spaced): the start needs no more
START_ROWS = 4000
#: a singular value below this share of the largest is an exact (structural) null direction
STRUCTURAL = 1e-9
#: random starts of the search for the map in the null space, and their seed (the start is reproducible)
STARTS = 40
SEED = 0
#: rows (evenly spaced) that judge the candidates by their angular residuals, and how many candidates
JUDGE_ROWS = 500
JUDGED = 12


@dataclass(frozen=True)
class RobotStart:
    """The algebraic solution, up to a similarity.

    Attributes (``m`` rows, ``L`` landmarks):
        landmarks: ``(L, 2)`` with the two gauge landmarks at ``(0, 0)`` and ``(1, 0)`` (NaN: not solved).
        positions: ``(m, 2)`` in the same frame (NaN for rows seeing fewer than 3 solved landmarks).
        headings: ``(m,)`` radians, in the same frame's rotation.
        gauge: the two pinned landmarks.
    """

    landmarks: NDArray[np.float64]
    positions: NDArray[np.float64]
    headings: NDArray[np.float64]
    gauge: tuple[int, int]


def _monomials(free: list[int]) -> tuple[dict[tuple[int, int], int], dict[tuple[int, int, int, int], int]]:
    """Indices of the linear monomials ``(u, a)`` and the bilinear ones ``(u, a, v, b)`` (``u < v``) of ``free``."""
    linear = {(u, a): i for i, (u, a) in enumerate((u, a) for u in free for a in range(2))}
    bilinear: dict[tuple[int, int, int, int], int] = {}
    for u, v in combinations(free, 2):
        for a in range(2):
            for b in range(2):
                bilinear[(u, a, v, b)] = len(linear) + len(bilinear)
    return linear, bilinear


def _minor_rows(
    n: NDArray[np.float64], quad: tuple[int, int, int, int], gauge: tuple[int, int], linear: dict, bilinear: dict
) -> NDArray[np.float64]:
    """``(r, n_monomials)`` the coefficients of the ``4 x 4`` minor of landmarks ``quad`` for ``r`` rows with
    normals ``n`` ``(r, L, 2)``."""
    r = n.shape[0]
    out = np.zeros((r, len(linear) + len(bilinear)))
    g1, g2 = gauge
    mvec = np.stack((-n[..., 1], n[..., 0]), axis=-1)
    for pj, pk in combinations(range(4), 2):
        j, k = quad[pj], quad[pk]
        rest = [quad[t] for t in range(4) if t not in (pj, pk)]
        # 2 x 2 minor of the constant columns (-n_x, -n_y) on the other two rows, with the Laplace sign
        minor = n[:, rest[0], 0] * n[:, rest[1], 1] - n[:, rest[0], 1] * n[:, rest[1], 0]
        coef = (-1.0) ** (pj + pk + 1) * minor  # rows pj, pk (0-based) and columns 0, 1
        B = n[:, j, :, None] * mvec[:, k, None, :] - mvec[:, j, :, None] * n[:, k, None, :]  # (r, 2, 2)
        if g1 in (j, k):
            continue
        if j == g2 or k == g2:
            other = k if j == g2 else j
            vec = B[:, 0, :] if j == g2 else B[:, :, 0]  # e_x^T B l_k, or l_j^T B e_x
            for a in range(2):
                out[:, linear[(other, a)]] += coef * vec[:, a]
            continue
        u, v = (j, k) if j < k else (k, j)
        for a in range(2):
            for b in range(2):
                val = B[:, a, b] if j < k else B[:, b, a]
                out[:, bilinear[(u, a, v, b)]] += coef * val
    return out


def robot_start(X: NDArray[np.float64]) -> RobotStart:
    """Landmarks, positions and headings from robot-frame bearings ``X`` ``(m, L)`` (radians, NaN = unseen), up
    to a similarity; see the module docs.

    Raises :class:`InvalidInputError` (field ``bearings``) with fewer than 4 landmarks, or too few rows seeing 4.
    """
    Xa = np.atleast_2d(np.asarray(X, dtype=np.float64))
    L = Xa.shape[1]
    seen = np.isfinite(Xa)
    rows4 = np.flatnonzero(np.count_nonzero(seen, axis=1) >= 4)
    counts = np.count_nonzero(seen[rows4], axis=0)
    usable = counts >= 4
    if int(usable.sum()) < 4 or rows4.size < 2 * int(usable.sum()):
        raise InvalidInputError(
            f"robot-frame bearings without headings need 4 landmarks seen together by many rows; {rows4.size} rows "
            f"see 4, {int(usable.sum())} landmarks are seen by 4 of them",
            field="bearings",
        )
    order = np.argsort(-counts, kind="stable")
    gauge = (int(order[0]), int(order[1]))
    free = [j for j in range(L) if usable[j] and j not in gauge]
    linear, bilinear = _monomials(free)
    pick = rows4[np.linspace(0, rows4.size - 1, min(START_ROWS, rows4.size)).astype(np.intp)]
    n = normals(np.where(usable[None, :], Xa[pick], np.nan))
    blocks = []
    for quad in combinations([j for j in range(L) if usable[j]], 4):
        have = np.flatnonzero(seen[pick][:, list(quad)].all(axis=1))
        if have.size:
            blocks.append(_minor_rows(n[have], quad, gauge, linear, bilinear))
    M = np.vstack(blocks)
    norms = np.linalg.norm(M, axis=1)
    M = M[norms > 0] / norms[norms > 0, None]
    sv, Vt = np.linalg.svd(M, full_matrices=False)[1:]
    # identities of the expansion give exact null vectors whatever the data; the map adds one more
    d = int(np.count_nonzero(sv < STRUCTURAL * sv[0])) + 1
    V = Vt[-d:].T
    rng = np.random.default_rng(SEED)
    roots = []
    for _ in range(STARTS):
        fit = least_squares(_off_span, rng.normal(0.0, 2.0, 2 * len(free)), args=(V, linear, bilinear, len(free)))
        roots.append((float(fit.cost), fit.x))
    # distinct candidates with distinct landmarks (all of them at one point fits every minor), the best few
    # by the null-space fit, each judged by the angular residuals of its poses
    judge = pick[np.linspace(0, pick.size - 1, min(JUDGE_ROWS, pick.size)).astype(np.intp)]
    best: tuple[float, NDArray[np.float64]] | None = None
    tried: list[NDArray[np.float64]] = []
    for _, y in sorted(roots, key=lambda r: r[0]):
        lm = np.full((L, 2), np.nan)
        lm[gauge[0]], lm[gauge[1]] = (0.0, 0.0), (1.0, 0.0)
        lm[free] = y.reshape(len(free), 2)
        placed = lm[np.isfinite(lm).all(axis=1)]
        gaps = np.hypot(*(placed[:, None, :] - placed[None, :, :]).transpose(2, 0, 1))
        if len(tried) >= JUDGED or gaps[np.triu_indices(len(placed), 1)].min() < 1e-3:
            continue
        if any(np.allclose(y, t, atol=1e-6) for t in tried):
            continue
        tried.append(y)
        angular = _angular_cost(Xa[judge], lm)
        if best is None or angular < best[0]:
            best = (angular, lm)
    assert best is not None
    landmarks = best[1]
    positions, headings = robot_poses(Xa, landmarks)
    return RobotStart(landmarks, positions, headings, gauge)


def _monomial_vector(y: NDArray[np.float64], linear: dict, bilinear: dict, k: int) -> NDArray[np.float64]:
    """The monomials of the free landmarks ``y`` (``2k,``: ``x, y`` of each, in order)."""
    free = sorted({u for u, _ in linear})
    where = {u: i for i, u in enumerate(free)}
    y2 = y.reshape(k, 2)
    m = np.zeros(len(linear) + len(bilinear))
    for (u, a), i in linear.items():
        m[i] = y2[where[u], a]
    for (u, a, v, b), i in bilinear.items():
        m[i] = y2[where[u], a] * y2[where[v], b]
    return m


def _off_span(
    y: NDArray[np.float64], V: NDArray[np.float64], linear: dict, bilinear: dict, k: int
) -> NDArray[np.float64]:
    """How far the monomials of ``y`` lie from the span of ``V`` (relative): 0 for a map that explains every row."""
    m = _monomial_vector(y, linear, bilinear, k)
    return np.asarray((m - V @ (V.T @ m)) / max(float(np.linalg.norm(m)), 1e-300))


def _angular_cost(X: NDArray[np.float64], landmarks: NDArray[np.float64]) -> float:
    """The median absolute angular residual of rows ``X`` posed by :func:`robot_poses` on ``landmarks``."""
    P, h = robot_poses(X, landmarks)
    d = landmarks[None, :, :] - P[:, None, :]
    r = wrap(X + h[:, None] - np.arctan2(d[..., 1], d[..., 0]))
    r = r[np.isfinite(r)]
    return float(np.median(np.abs(r))) if r.size else np.inf


def robot_poses(
    X: NDArray[np.float64], landmarks: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(positions (m, 2), headings (m,))`` of robot-frame rows ``X`` ``(m, L)`` given ``landmarks`` ``(L, 2)``:
    the null vector of each row's ``A_i(l)`` (NaN for rows seeing fewer than 3 known landmarks)."""
    known: NDArray[np.bool_] = np.asarray(np.isfinite(landmarks).all(axis=1))
    ok = np.isfinite(X) & known[None, :]
    rows = np.count_nonzero(ok, axis=1) >= 3
    n = normals(np.where(ok, X, np.nan))
    lm = np.nan_to_num(landmarks)
    mvec = np.stack((-n[..., 1], n[..., 0]), axis=-1)
    A = np.stack(
        (np.einsum("ijk,jk->ij", n, lm), np.einsum("ijk,jk->ij", mvec, lm), -n[..., 0], -n[..., 1]), axis=2
    )  # (m, L, 4); unseen rows are 0
    z = np.linalg.svd(A, full_matrices=True)[2][:, -1, :]  # (m, 4)
    norm = np.hypot(z[:, 0], z[:, 1])
    z = z / np.where(norm > 0, norm, 1.0)[:, None]
    h = np.arctan2(z[:, 1], z[:, 0])
    c, s = np.cos(h), np.sin(h)
    P = np.column_stack((c * z[:, 2] - s * z[:, 3], s * z[:, 2] + c * z[:, 3]))
    # the half-turn (-z) fits the lines as well; the bearings point at the landmarks for one of the two
    d = lm[None, :, :] - P[:, None, :]
    cosines = np.where(ok, np.cos(np.where(ok, X, 0.0) + h[:, None] - np.arctan2(d[..., 1], d[..., 0])), 0.0)
    flip = cosines.sum(axis=1) < 0
    h = np.where(flip, h + np.pi, h)
    h = np.mod(h + np.pi, 2 * np.pi) - np.pi
    P = np.where(rows[:, None], P, np.nan)
    return P, np.where(rows, h, np.nan)
