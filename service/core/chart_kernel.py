"""Compiled scoring of a few bearing vectors under one missing pattern (numba).

A localize query is one vector of a handful of bearings.  Scored with numpy it
costs a dozen calls on 4-element arrays; on Python floats about 15 us warm and
three times that with the cold caches a query meets between network requests.
These kernels do the same arithmetic in one compiled call of about a
microsecond per vector: :func:`score_rows` for what
:class:`~service.core.metrics.FusedScorer` computes (the measure's scores, the
Mahalanobis best cell and its squared distance), :func:`weighted_rows` for
the probability-weighted cell centres, and :func:`locate_rows` for everything a
localize answer needs in one call (the posterior, its best cell, its weighted
centre and the distance for the unknown-place test).  Each call from Python
costs a few microseconds of argument checks before the compiled code runs, and
three times that with cold caches, so the localize path makes one call, not three.

The operations are those of the vectorised numpy path (``metrics._chart_features``,
``metrics._normalise``, ``GaussianCells._joint_direct``): a row whose chart
coordinates lie inside the safe band takes the quadratic-feature product, any
other row wraps each residual; ``np.rint`` rounds half to even; log-likelihoods
are clipped at :data:`EXP_FLOOR` before ``exp``.  Products and sums run in a
fixed order per row, so a row's answer does not depend on the other rows of
its call (a query answered in a group equals the same query answered alone, bit
for bit), and equals the numpy path's up to floating-point rounding.

Each kernel is compiled once, at import, for the signatures it is called
with, and cached on disk (``$NUMBA_CACHE_DIR`` when set, else ``__pycache__``
beside this file, else numba's user cache directory: the first of them numba
may write to), so later processes load it in a tenth of a second instead of
compiling for a second and a half.  The kernels release the GIL while they run,
as the numpy calls they replace did, so a flood of queries still lets the ingest
and training threads in.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

#: ``output`` of the scorer -> the kernel's ``mode`` argument
MODES = {"joint": 0, "log_proba": 1, "proba": 2}

#: log-probabilities are clipped here before exp(): below about -708 exp() is subnormal and slow
EXP_FLOOR = -700.0

_TWO_PI = 2.0 * math.pi
_F8_1D = types.float64[::1]
_F8_2D = types.float64[:, ::1]
_I8_1D = types.intp[::1]
#: a read-only C-ordered float matrix: numba passes writable arrays to such an argument too
_F8_2D_RO = types.Array(types.float64, 2, "C", readonly=True)
#: the arguments of one missing pattern's weights, from the rows ``X`` to ``maha_start`` (see :func:`score_rows`)
_PATTERN_ARGS = (
    *(_F8_2D, _F8_1D, _F8_1D, _I8_1D, _I8_1D, _F8_2D, _F8_2D, types.float64[:, :, ::1], _F8_1D),
    *(types.intp, types.intp),
)
_SCORE_SIGNATURE = types.void(*_PATTERN_ARGS, types.intp, _I8_1D, types.float64, _F8_2D, _I8_1D, _F8_1D)
# the centres are read-only (a snapshot's arrays are)
_LOCATE_SIGNATURE = types.void(*_PATTERN_ARGS, _I8_1D, _F8_2D_RO, _F8_2D, _I8_1D, _F8_2D, _F8_1D)


@njit(cache=True, nogil=True)
def _normalise_row(z: NDArray[np.float64], n: int, mode: int) -> None:  # pragma: no cover - compiled
    """Turn the first ``n`` joint log-likelihoods of ``z`` into ``mode`` in place (see :func:`score_rows`)."""
    if mode == 0:
        return
    top = z[0]
    for r in range(1, n):
        if z[r] > top:
            top = z[r]
    total = 0.0
    for r in range(n):
        v = z[r] - top
        if not v > EXP_FLOOR:
            v = EXP_FLOOR
        if mode == 2:
            v = math.exp(v)
            total += v
        else:
            total += math.exp(v)
        z[r] = v
    if mode == 2:
        inv = 1.0 / total
        for r in range(n):
            z[r] *= inv
    else:
        log_total = math.log(total)
        for r in range(n):
            z[r] -= log_total


@njit(cache=True, nogil=True)
def _joint_row(
    x: NDArray[np.float64],
    centre: NDArray[np.float64],
    bound: NDArray[np.float64],
    pair_j: NDArray[np.intp],
    pair_k: NDArray[np.intp],
    weights_t: NDArray[np.float64],
    means: NDArray[np.float64],
    precisions: NDArray[np.float64],
    joint_const: NDArray[np.float64],
    feats: NDArray[np.float64],
    resid: NDArray[np.float64],
    z: NDArray[np.float64],
) -> None:  # pragma: no cover - compiled
    """Write into ``z`` ``(R,)`` the joint log-likelihoods of one fully seen sub-vector ``x`` ``(s,)``, rad.

    The arrays are those of :func:`score_rows`; ``feats`` ``(P + s + 1,)`` and
    ``resid`` ``(s,)`` are scratch space.
    """
    s = x.shape[0]
    n_pairs = pair_j.shape[0]
    n_rows, n_feats = weights_t.shape
    on_chart = True
    for j in range(s):
        y = x[j] - centre[j]
        y -= _TWO_PI * np.rint(y * (1.0 / _TWO_PI))
        if abs(y) >= bound[j]:
            on_chart = False
            break
        feats[n_pairs + j] = y
    if on_chart:
        for f in range(n_pairs):
            feats[f] = feats[n_pairs + pair_j[f]] * feats[n_pairs + pair_k[f]]
        feats[n_feats - 1] = 1.0
        for r in range(n_rows):
            acc = 0.0
            for f in range(n_feats):
                acc += weights_t[r, f] * feats[f]
            z[r] = acc
    else:  # some residual may wrap: wrap each one, then the quadratic form
        for r in range(n_rows):
            for j in range(s):
                resid[j] = (x[j] - means[r, j] + math.pi) % _TWO_PI - math.pi
            q = 0.0
            for j in range(s):
                acc = 0.0
                for k in range(s):
                    acc += precisions[r, j, k] * resid[k]
                q += resid[j] * acc
            z[r] = joint_const[r] - 0.5 * q


@njit(cache=True, nogil=True)
def _mahalanobis_best(
    z: NDArray[np.float64], n_usable: int, maha_start: int, joint_const: NDArray[np.float64]
) -> tuple[int, float]:  # pragma: no cover - compiled
    """``(first best usable cell among the U, its squared Mahalanobis distance)`` from the joints ``z``."""
    b = 0
    for r in range(1, n_usable):
        if z[maha_start + r] > z[maha_start + b]:
            b = r
    return b, 2.0 * (joint_const[maha_start + b] - z[maha_start + b])


@njit(cache=True, nogil=True)
def _write_row(
    z: NDArray[np.float64], n_usable: int, cols: NDArray[np.intp], fill: float, row: NDArray[np.float64]
) -> None:  # pragma: no cover - compiled
    """Spread the ``U`` usable cells' scores ``z[:U]`` over the ``K`` cells of ``row``, ``fill`` elsewhere."""
    if n_usable < row.shape[0]:
        row[:] = fill
    for r in range(n_usable):
        row[cols[r]] = z[r]


@njit(cache=True, nogil=True)
def _weighted_row(
    p: NDArray[np.float64], centres: NDArray[np.float64], out: NDArray[np.float64]
) -> None:  # pragma: no cover - compiled
    """``out = p @ centres`` for one row ``p`` ``(K,)`` of weights, ``out`` ``(d,)``, each sum in cell order."""
    for c in range(centres.shape[1]):
        acc = 0.0
        for k in range(centres.shape[0]):
            acc += p[k] * centres[k, c]
        out[c] = acc


@njit(_SCORE_SIGNATURE, cache=True, nogil=True)
def score_rows(
    X: NDArray[np.float64],
    centre: NDArray[np.float64],
    bound: NDArray[np.float64],
    pair_j: NDArray[np.intp],
    pair_k: NDArray[np.intp],
    weights_t: NDArray[np.float64],
    means: NDArray[np.float64],
    precisions: NDArray[np.float64],
    joint_const: NDArray[np.float64],
    n_usable: int,
    maha_start: int,
    mode: int,
    cols: NDArray[np.intp],
    fill: float,
    out: NDArray[np.float64],
    best: NDArray[np.intp],
    d2: NDArray[np.float64],
) -> None:  # pragma: no cover - compiled; exercised through FusedScorer
    """Score ``B`` fully seen sub-vectors against the ``U`` usable cells of two stacked measures.

    Rows ``0..U`` of the stacked arrays belong to the measure scored, rows
    ``maha_start..maha_start + U`` to the Mahalanobis measure (the same rows when
    ``maha_start`` is 0); ``R`` is ``U`` or ``2U``.

    Args:
        X: ``(B, s)`` bearings of the seen landmarks, rad.
        centre, bound: ``(s,)`` the chart centre and the half-width of its safe band, rad.
        pair_j, pair_k: ``(P,)`` the landmark pairs of the quadratic features.
        weights_t: ``(R, P + s + 1)`` joint log-likelihood weights of the features.
        means: ``(R, s)`` cell means, rad; ``precisions``: ``(R, s, s)``, rad⁻².
        joint_const: ``(R,)`` log-normaliser plus log prior of each cell.
        n_usable: ``U``; ``maha_start``: first Mahalanobis row.
        mode: 0 joint log-likelihood, 1 log posterior, 2 posterior (see :data:`MODES`).
        cols: ``(U,)`` the usable cells' indices among all ``K``; ``fill``: the score of the others.
        out: ``(B, K)`` written with the measure's scores in ``mode``.
        best: ``(B,)`` written with the first Mahalanobis best cell (0-based among all ``K``).
        d2: ``(B,)`` written with its squared Mahalanobis distance.
    """
    s = X.shape[1]
    feats = np.empty(weights_t.shape[1])
    resid = np.empty(s)
    z = np.empty(weights_t.shape[0])
    for i in range(X.shape[0]):
        _joint_row(X[i], centre, bound, pair_j, pair_k, weights_t, means, precisions, joint_const, feats, resid, z)
        b, d2[i] = _mahalanobis_best(z, n_usable, maha_start, joint_const)
        best[i] = cols[b]
        _normalise_row(z, n_usable, mode)
        _write_row(z, n_usable, cols, fill, out[i])


@njit(_LOCATE_SIGNATURE, cache=True, nogil=True)
def locate_rows(
    X: NDArray[np.float64],
    centre: NDArray[np.float64],
    bound: NDArray[np.float64],
    pair_j: NDArray[np.intp],
    pair_k: NDArray[np.intp],
    weights_t: NDArray[np.float64],
    means: NDArray[np.float64],
    precisions: NDArray[np.float64],
    joint_const: NDArray[np.float64],
    n_usable: int,
    maha_start: int,
    cols: NDArray[np.intp],
    centres: NDArray[np.float64],
    proba: NDArray[np.float64],
    cell: NDArray[np.intp],
    position: NDArray[np.float64],
    d2: NDArray[np.float64],
) -> None:  # pragma: no cover - compiled; exercised through FusedScorer.locate_rows
    """What a localize answer needs of ``B`` fully seen sub-vectors, in one call.

    :func:`score_rows` in ``proba`` mode (fill 0), then for each row the most
    probable cell (the first maximum, as ``numpy.argmax``) and the
    probability-weighted cell centre (as :func:`weighted_rows`): bit for bit
    what those three give, one dispatch instead of three.

    Args:
        X ... cols: as for :func:`score_rows`.
        centres: ``(K, d)`` cell centres, metres.
        proba: ``(B, K)`` written with the posterior of each row.
        cell: ``(B,)`` written with the most probable cell, 0-based.
        position: ``(B, d)`` written with ``proba @ centres``, each sum in cell order.
        d2: ``(B,)`` written with the squared Mahalanobis distance to the Mahalanobis best cell.
    """
    s = X.shape[1]
    K = centres.shape[0]
    feats = np.empty(weights_t.shape[1])
    resid = np.empty(s)
    z = np.empty(weights_t.shape[0])
    for i in range(X.shape[0]):
        _joint_row(X[i], centre, bound, pair_j, pair_k, weights_t, means, precisions, joint_const, feats, resid, z)
        _, d2[i] = _mahalanobis_best(z, n_usable, maha_start, joint_const)
        _normalise_row(z, n_usable, 2)
        row = proba[i]
        _write_row(z, n_usable, cols, 0.0, row)
        top = 0
        for k in range(K):
            if row[k] != row[k]:  # numpy.argmax returns the first NaN
                top = k
                break
            if row[k] > row[top]:
                top = k
        cell[i] = top
        _weighted_row(row, centres, position[i])


# the centres are read-only (a snapshot's arrays are)
@njit(types.void(_F8_2D, _F8_2D_RO, _F8_2D), cache=True, nogil=True)
def weighted_rows(
    P: NDArray[np.float64], centres: NDArray[np.float64], out: NDArray[np.float64]
) -> None:  # pragma: no cover - compiled
    """``out = P @ centres`` row by row, each sum in cell order.

    Args:
        P: ``(m, K)`` weights (probabilities) per row.
        centres: ``(K, d)`` points, e.g. cell centres in metres.
        out: ``(m, d)`` written with the weighted sums.
    """
    for i in range(P.shape[0]):
        _weighted_row(P[i], centres, out[i])


def weighted_centres(P: NDArray[np.float64], centres: NDArray[np.float64]) -> NDArray[np.float64]:
    """``P @ centres`` ``(m, d)`` through :func:`weighted_rows`: each row's sums in cell order, whatever ``m``.

    Args:
        P: ``(m, K)`` probabilities per row.
        centres: ``(K, d)`` cell centres, metres.
    """
    out = np.empty((P.shape[0], centres.shape[1]))
    weighted_rows(np.ascontiguousarray(P, dtype=np.float64), np.ascontiguousarray(centres, dtype=np.float64), out)
    return out
