"""The compiled per-query path (numba): everything a localize answer needs of a few bearing vectors.

A localize query is one vector of a handful of bearings.  Scored with numpy it
costs a dozen calls on 4-element arrays (15 us warm, three times that with the
cold caches a query meets between network requests).  :func:`locate_rows` does
the whole answer in one compiled call of about a microsecond per vector, from
the bearings as they were sent: the conversion to radians, the measure's
posterior, its most probable cell, the probability-weighted cell centre and the
unknown-place test.  :func:`weighted_rows` gives the weighted centres alone.
Each call from Python costs numba's dispatcher a type check per argument (about
0.3 us, three times that with cold caches), so a pattern's dozen weight arrays
travel packed in two flat arrays (:func:`pack_pattern`, read back as views by
:func:`_unpack`).  :class:`service.core.locate.Locator` is the one caller.

The operations are those of the numpy reference path, :mod:`service.core.metrics`
(``wire.to_radians``, ``GaussianCells._joint``, ``metrics._normalise``): a row
whose chart coordinates lie inside the safe band takes the quadratic-feature
product, any other row wraps each residual; ``np.rint`` rounds half to even;
log-likelihoods are clipped at :data:`EXP_FLOOR` before ``exp``.  Products and
sums run in a fixed order per row, so a row's answer does not depend on the
other rows of its call (a query answered in a group equals the same query
answered alone, bit for bit), and equals the numpy path's up to floating-point
rounding.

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
from typing import Any

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

#: log-probabilities are clipped here before exp(): below about -708 exp() is subnormal and slow
EXP_FLOOR = -700.0

_TWO_PI = 2.0 * math.pi
#: the factor numpy's ``deg2rad`` multiplies by (so degrees convert bit for bit as :func:`service.wire.to_radians`)
_DEG_TO_RAD = math.pi / 180.0
_F8_2D = types.float64[:, ::1]
_B1_1D = types.boolean[::1]
#: read-only C-ordered float arrays: numba passes writable arrays to such an argument too
_F8_1D_RO = types.Array(types.float64, 1, "C", readonly=True)
_F8_2D_RO = types.Array(types.float64, 2, "C", readonly=True)
_I8_1D_RO = types.Array(types.intp, 1, "C", readonly=True)
#: a missing pattern's weights, packed by :func:`pack_pattern` (two arguments instead of a dozen: each
#: argument costs numba's dispatcher a type check on every call)
_PATTERN_ARGS = (_F8_1D_RO, _I8_1D_RO)
# the fixed arguments first (a pattern's weights, the thresholds), as the locator keeps them
_LOCATE_SIGNATURE = types.intp(*_PATTERN_ARGS, _F8_1D_RO, _F8_2D, _B1_1D, _F8_2D_RO, _F8_2D)
#: the header of a pattern's integer block: s, P, R, F, U, maha_start, K (then idx, pair_j, pair_k, cols)
_HEADER = 7


def pack_pattern(
    idx: NDArray[np.intp],
    centre: NDArray[np.float64],
    bound: NDArray[np.float64],
    pairs: tuple[NDArray[np.intp], NDArray[np.intp]],
    weights_t: NDArray[np.float64],
    means: NDArray[np.float64],
    precisions: NDArray[np.float64],
    joint_const: NDArray[np.float64],
    maha_start: int,
    cols: NDArray[np.intp],
    n_cells: int,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """One missing pattern's weights as the two flat, read-only arrays the kernels take.

    Args (``s`` seen landmarks, ``P`` landmark pairs, ``U`` usable cells of each of the
    ``R`` = ``U`` or ``2U`` stacked rows, ``F = P + s + 1`` features, ``K`` cells):
        idx: ``(s,)`` the seen landmarks.
        centre, bound: ``(s,)`` the chart centre and the half-width of its safe band, rad.
        pairs: ``(P,)`` twice, the landmark pairs (among the seen ones) of the quadratic features.
        weights_t: ``(R, F)`` joint log-likelihood weights of the features.
        means: ``(R, s)`` cell means, rad; ``precisions``: ``(R, s, s)``, rad⁻².
        joint_const: ``(R,)`` log-normaliser plus log prior of each row.
        maha_start: first row of the Mahalanobis measure (0: the measure is the Mahalanobis one).
        cols: ``(U,)`` the usable cells' indices among the ``K``.
        n_cells: ``K``.

    Returns ``(floats, ints)``: ``centre, bound, weights_t, means, precisions,
    joint_const`` flattened in that order, and ``s, P, R, F, U, maha_start, K, idx,
    pair_j, pair_k, cols``; :func:`_unpack` reads them back as views.
    """
    R, F = weights_t.shape
    s, P, U = idx.size, pairs[0].size, cols.size
    header = np.array([s, P, R, F, U, maha_start, n_cells], dtype=np.intp)
    ints = np.concatenate([header, idx, pairs[0], pairs[1], cols]).astype(np.intp)
    floats = np.concatenate([a.ravel() for a in (centre, bound, weights_t, means, precisions, joint_const)])
    floats = np.ascontiguousarray(floats, dtype=np.float64)
    ints.flags.writeable = False
    floats.flags.writeable = False
    return floats, ints


@njit(cache=True, nogil=True)
def _unpack(f: NDArray[np.float64], i: NDArray[np.intp]) -> tuple[Any, ...]:  # pragma: no cover - compiled
    """The arrays :func:`pack_pattern` packed, as views: ``(s, U, maha_start, K, idx, centre, bound, pair_j,
    pair_k, weights_t, means, precisions, joint_const, cols)``."""
    s, P, R, F, U, maha_start, K = i[0], i[1], i[2], i[3], i[4], i[5], i[6]
    o = _HEADER
    idx = i[o : o + s]
    pair_j = i[o + s : o + s + P]
    pair_k = i[o + s + P : o + s + 2 * P]
    cols = i[o + s + 2 * P : o + s + 2 * P + U]
    centre = f[0:s]
    bound = f[s : 2 * s]
    o = 2 * s
    weights_t = f[o : o + R * F].reshape((R, F))
    o += R * F
    means = f[o : o + R * s].reshape((R, s))
    o += R * s
    precisions = f[o : o + R * s * s].reshape((R, s, s))
    o += R * s * s
    joint_const = f[o : o + R]
    return s, U, maha_start, K, idx, centre, bound, pair_j, pair_k, weights_t, means, precisions, joint_const, cols


@njit(cache=True, nogil=True)
def _posterior_row(z: NDArray[np.float64], n: int) -> None:  # pragma: no cover - compiled
    """Turn the first ``n`` joint log-likelihoods of ``z`` into posterior probabilities in place.

    The operations of ``metrics._normalise`` in ``proba`` mode, on one row: subtract the
    maximum, clip at :data:`EXP_FLOOR`, ``exp``, multiply by the reciprocal of the sum.
    """
    top = z[0]
    for r in range(1, n):
        if z[r] > top:
            top = z[r]
    total = 0.0
    for r in range(n):
        v = z[r] - top
        if not v > EXP_FLOOR:
            v = EXP_FLOOR
        v = math.exp(v)
        total += v
        z[r] = v
    inv = 1.0 / total
    for r in range(n):
        z[r] *= inv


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

    The weight arrays are a pattern's, as :func:`pack_pattern` describes them;
    ``feats`` ``(P + s + 1,)`` and ``resid`` ``(s,)`` are scratch space.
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


@njit(cache=True, nogil=True)
def _seen_radians(
    raw: NDArray[np.float64], deg: bool, idx: NDArray[np.intp], x: NDArray[np.float64]
) -> bool:  # pragma: no cover - compiled
    """Write into ``x`` ``(s,)`` the bearings ``raw[idx]`` in radians wrapped to ``[-pi, pi)``; whether all are seen.

    The operations of :func:`service.wire.to_radians` (``b * pi/180`` for degrees,
    then ``(b + pi) mod 2pi - pi`` with a floor modulo), so the radians are its own,
    bit for bit.  ``False`` when one of them is NaN (a landmark the pattern sees is
    not seen in this row) or infinite.
    """
    for j in range(idx.shape[0]):
        v = raw[idx[j]]
        if v - v != 0.0:  # NaN or an infinity (NaN compares unequal to everything)
            return False
        if deg:
            v = v * _DEG_TO_RAD
        x[j] = (v + math.pi) % _TWO_PI - math.pi
    return True


@njit(_LOCATE_SIGNATURE, cache=True, nogil=True)
def locate_rows(
    floats: NDArray[np.float64],
    ints: NDArray[np.intp],
    thresholds: NDArray[np.float64],
    raw: NDArray[np.float64],
    deg: NDArray[np.bool_],
    centres: NDArray[np.float64],
    out: NDArray[np.float64],
) -> int:  # pragma: no cover - compiled; exercised through service.core.locate.Locator
    """Everything a localize answer needs of ``B`` bearing vectors as they arrived, in one call.

    Each row's bearings of the pattern's seen landmarks go to radians (as
    :func:`service.wire.to_radians`), then the joint log-likelihoods of the usable
    cells under the measure and the Mahalanobis measure (:func:`_joint_row`), the
    posterior of the measure (probability 0 for the other cells), its most probable
    cell (the first maximum, as ``numpy.argmax``), the probability-weighted cell
    centre (as :func:`weighted_rows`) and the unknown-place test (the squared
    Mahalanobis distance to the Mahalanobis best cell above ``thresholds[s]``).

    Args:
        floats, ints: the pattern's weights (:func:`pack_pattern`).
        thresholds: ``(L + 1,)`` the squared distance beyond which a vector seeing ``s`` landmarks is unknown.
        raw: ``(B, L)`` bearings as sent (radians or degrees, NaN = unseen).
        deg: ``(B,)`` whether each row is in degrees.
        centres: ``(K, d)`` cell centres, metres.
        out: ``(B, K + d + 2)`` written per row with the posterior ``[:K]``, the weighted
            centre ``[K:K + d]``, the 0-based most probable cell ``[K + d]`` and the
            unknown flag (1.0 or 0.0) ``[K + d + 1]``.  A row in which a landmark of the
            pattern is not seen (or is infinite) gets cell ``-1`` and nothing else.

    Returns the number of rows that got cell ``-1``.
    """
    s, U, maha_start, K, idx, centre, bound, pair_j, pair_k, weights_t, means, precisions, joint_const, cols = _unpack(
        floats, ints
    )
    d = centres.shape[1]
    threshold = thresholds[s]
    x = np.empty(s)
    feats = np.empty(weights_t.shape[1])
    resid = np.empty(s)
    z = np.empty(weights_t.shape[0])
    missed = 0
    for i in range(raw.shape[0]):
        row = out[i]
        if not _seen_radians(raw[i], deg[i], idx, x):
            row[K + d] = -1.0
            missed += 1
            continue
        _joint_row(x, centre, bound, pair_j, pair_k, weights_t, means, precisions, joint_const, feats, resid, z)
        _, d2 = _mahalanobis_best(z, U, maha_start, joint_const)
        _posterior_row(z, U)
        proba = row[:K]
        _write_row(z, U, cols, 0.0, proba)
        top = 0
        for k in range(K):
            if proba[k] != proba[k]:  # numpy.argmax returns the first NaN
                top = k
                break
            if proba[k] > proba[top]:
                top = k
        _weighted_row(proba, centres, row[K : K + d])
        row[K + d] = top
        row[K + d + 1] = 1.0 if d2 > threshold else 0.0
    return missed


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
