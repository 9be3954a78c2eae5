"""The three similarity measures as per-cell Gaussian log-likelihoods.

All three measures of the paper are negative log-densities of a Gaussian per
cell; they differ only in the covariance each cell gets:

* ``euclidean``: ``sigma² I`` with one *pooled* variance for all cells and
  landmarks, so the ranking is the plain Euclidean distance to the cell mean,
  and the probabilities are calibrated by an isotropic Gaussian;
* ``naive_bayes``: ``diag(sigma_ji²)``, the paper's Eq. 1 (``theta_i`` is the
  log-normaliser ``sum_j log(sqrt(2 pi) sigma_ji)``);
* ``mahalanobis``: the full cell covariance ``C_i``, the negative log of Eq. 2
  (``log |C_i|`` included).

Residuals are always *wrapped* differences ``wrap(x - mu_i)``, so a cell whose
bearings straddle +-pi is handled right.  A missing bearing (NaN) is
marginalised: a Gaussian's marginal over the seen landmarks ``S`` is the
sub-vector ``mu_S`` with the sub-covariance ``C_SS``, for each measure alike.
Marginals are factored once per missing-pattern and cached.

Speed: for rows with every bearing within a safe band of a per-landmark chart
centre ``c`` (so that no residual can wrap), ``wrap(x - mu_i) = y - delta_i``
with ``y = wrap(x - c)`` and ``delta_i = wrap(mu_i - c)``, and the quadratic
form of every cell is one matrix product of the features
``[y_j y_l (j <= l), y_j, 1]`` with precomputed weights.  Other rows take the
direct path (wrap each residual, then the quadratic form); both give the same
numbers up to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .angles import TWO_PI, circular_mean, wrap
from .chart_kernel import EXP_FLOOR, MODES, direct_entry, locate_rows, pack_pattern, score_rows

LOG_2PI = math.log(2.0 * math.pi)

#: rows scored per block: keeps the temporaries in cache
BLOCK_ROWS = 2048

#: pattern groups of at most this many rows are scored by the compiled kernel (one call, no numpy temporaries);
#: larger ones by numpy's matrix products
KERNEL_ROWS = 64

_ONE = np.ones(1)

#: ``locate(raw, deg, centres, out) -> rows left with cell -1``: :meth:`FusedScorer.all_seen_locator`
Locate = Callable[[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]], int]


def factor_covariances(cov: NDArray[np.float64], reg: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Precision matrices and log-determinants of ``cov + reg I`` (``(K, s, s)`` rad²).

    The rule for a matrix that is not positive definite even after the ridge
    ``reg`` (too few samples, collinear data, an indefinite pairwise-complete
    estimate): add a jitter of ``1e-10 * mean variance`` to the diagonal and
    grow it tenfold until the Cholesky factorisation succeeds.  Well-posed cells
    never see the jitter.

    Returns:
        ``(precision (K, s, s) rad⁻², logdet (K,))``.
    """
    K, s, _ = cov.shape
    eye = np.eye(s)
    base = cov + reg * eye
    try:
        chol = np.linalg.cholesky(base)
    except np.linalg.LinAlgError:
        chol = np.empty_like(base)
        for k in range(K):
            scale = float(np.mean(np.abs(np.diag(cov[k])))) or 1.0
            jitter = 0.0
            while True:
                try:
                    chol[k] = np.linalg.cholesky(base[k] + jitter * eye)
                    break
                except np.linalg.LinAlgError:
                    jitter = 1e-10 * scale if jitter == 0.0 else jitter * 10.0
    inv_chol = np.linalg.inv(chol)
    precision = np.swapaxes(inv_chol, 1, 2) @ inv_chol
    logdet = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)
    return precision, logdet


Output = Literal["joint", "log_proba", "proba"]


def _chart_features(sub: NDArray[np.float64], marg: _Marginal) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Chart coordinates ``y = wrap(x - centre)`` ``(s, B)`` and the features ``[y_j y_l (j <= l), y_j, 1]``
    ``(n_features, B)`` of a block of fully seen sub-vectors ``sub`` ``(B, s)``."""
    y = np.subtract(sub.T, marg.centre[:, None], order="C")
    y -= TWO_PI * np.rint(y * (1.0 / TWO_PI))
    n_pairs = marg.pairs[0].size
    B = y.shape[1]
    feats = np.empty((marg.joint_weights_t.shape[1], B))
    if B <= 64:
        np.multiply(y[marg.pairs[0]], y[marg.pairs[1]], out=feats[:n_pairs])
    else:  # row by row beats fancy indexing on long rows
        for f, (j, l) in enumerate(zip(marg.pairs[0], marg.pairs[1], strict=True)):
            np.multiply(y[j], y[l], out=feats[f])
    feats[n_pairs:-1] = y
    feats[-1] = 1.0
    return y, feats


def _normalise(z: NDArray[np.float64], output: Output) -> None:
    """Turn joint log-likelihoods ``z`` (``(U, B)`` or ``(U,)``, cells along axis 0) into ``output``, in place."""
    if output != "joint":
        z -= z.max(axis=0)
        # The clip (see EXP_FLOOR) changes a probability below 1e-304 by less than 1e-304.
        np.maximum(z, EXP_FLOOR, out=z)
        if output == "proba":
            np.exp(z, out=z)
            z *= 1.0 / z.sum(axis=0)
        else:
            z -= np.log(np.exp(z).sum(axis=0))


def _unsafe_rows(y: NDArray[np.float64], marg: _Marginal) -> NDArray[np.intp]:
    """Columns of chart coordinates ``y`` ``(s, B)`` where some residual may wrap (the direct path scores them)."""
    return np.flatnonzero((np.abs(y) >= marg.bound[:, None]).any(axis=0))


@dataclass(frozen=True)
class _Marginal:
    """One missing-pattern's marginal Gaussians: everything the scorer needs for rows seeing ``idx``.

    ``K`` is all cells, ``U`` the usable ones (columns ``cols``), ``s`` the seen landmarks.
    """

    idx: NDArray[np.intp]  # seen landmarks, (s,)
    all_seen: bool  # idx is every landmark
    mean: NDArray[np.float64]  # (K, s) rad
    precision: NDArray[np.float64]  # (K, s, s) rad⁻²
    log_norm: NDArray[np.float64]  # (K,) -0.5 * (s log 2pi + log|C_SS|)
    d2_weights: NDArray[np.float64]  # (n_features, K): features @ weights = squared Mahalanobis distance
    joint_weights_t: NDArray[np.float64]  # (U, n_features): weights @ features = log p(x|cell) + log prior
    joint_const: NDArray[np.float64]  # (U,) log_norm + log prior of the usable cells
    pairs: tuple[NDArray[np.intp], NDArray[np.intp]]  # upper-triangle indices of the features
    centre: NDArray[np.float64]  # (s,) chart centre of the seen landmarks, rad
    bound: NDArray[np.float64]  # (s,) |y_j| below this -> no residual wraps


@dataclass(frozen=True)
class GaussianCells:
    """Per-cell Gaussians over wrapped bearing residuals, with priors, ready to score.

    Attributes (``K`` cells, ``L`` landmarks):
        mean: ``(K, L)`` circular mean bearings, radians.
        cov: ``(K, L, L)`` covariance of each cell's Gaussian, rad².
        usable: ``(K,)`` cells that may be predicted; the others score ``-inf``.
        log_prior: ``(K,)`` log prior of each cell (used by :meth:`score`).
        reg: ridge added to every (sub-)covariance diagonal, rad².

    Immutable but for a cache of marginals per missing pattern, filled on first
    use; concurrent readers may at worst factor the same marginal twice.
    """

    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    usable: NDArray[np.bool_]
    log_prior: NDArray[np.float64]
    reg: float
    centre: NDArray[np.float64] = field(init=False, repr=False)
    cols: NDArray[np.intp] = field(init=False, repr=False)
    _cache: dict[bytes, _Marginal] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        usable = self.usable & np.isfinite(self.log_prior)
        object.__setattr__(self, "usable", usable)
        object.__setattr__(self, "cols", np.flatnonzero(usable))
        centre = circular_mean(np.where(usable[:, None], self.mean, np.nan), axis=0)
        object.__setattr__(self, "centre", np.where(np.isnan(centre), 0.0, centre))
        # Unusable cells get harmless numbers so the algebra stays finite; they are masked to -inf.
        L = self.mean.shape[1]
        safe_mean = np.where(usable[:, None], np.nan_to_num(self.mean), 0.0)
        safe_cov = np.where(usable[:, None, None], np.nan_to_num(self.cov), np.eye(L))
        object.__setattr__(self, "mean", safe_mean)
        object.__setattr__(self, "cov", safe_cov)

    @property
    def n_cells(self) -> int:
        """Number of cells ``K``."""
        return int(self.mean.shape[0])

    @property
    def _all_seen_key(self) -> bytes:
        """Cache key of the pattern "every landmark seen"."""
        return b"\x01" * self.mean.shape[1]

    def marginal(self, seen: NDArray[np.bool_]) -> _Marginal:
        """The marginal Gaussians over the landmarks flagged in ``seen`` (``(L,)``), cached per pattern."""
        key = seen.tobytes()
        found = self._cache.get(key)
        if found is not None:
            return found
        idx = np.flatnonzero(seen)
        mean = self.mean[:, idx]
        cov = self.cov[np.ix_(np.arange(self.n_cells), idx, idx)]
        precision, logdet = factor_covariances(cov, self.reg)
        s = idx.size
        log_norm = -0.5 * (s * LOG_2PI + logdet)
        centre = self.centre[idx]
        delta = wrap(mean - centre)  # (K, s)
        iu = np.triu_indices(s)
        twice_off = np.where(iu[0] == iu[1], 1.0, 2.0)
        p_delta = np.einsum("kij,kj->ki", precision, delta)
        d2_weights = np.empty((iu[0].size + s + 1, self.n_cells))
        d2_weights[: iu[0].size] = (precision[:, iu[0], iu[1]] * twice_off).T
        d2_weights[iu[0].size : -1] = -2.0 * p_delta.T
        d2_weights[-1] = np.einsum("ki,ki->k", delta, p_delta)
        joint_const = log_norm[self.cols] + self.log_prior[self.cols]
        joint_weights = -0.5 * d2_weights[:, self.cols]
        joint_weights[-1] += joint_const
        active = np.abs(delta[self.cols]) if self.cols.size else np.zeros((1, s))
        bound = np.pi - active.max(axis=0) - 1e-9
        found = _Marginal(
            idx=idx,
            all_seen=bool(seen.all()),
            mean=mean,
            precision=precision,
            log_norm=log_norm,
            d2_weights=d2_weights,
            joint_weights_t=np.ascontiguousarray(joint_weights.T),
            joint_const=joint_const,
            pairs=(iu[0], iu[1]),
            centre=centre,
            bound=bound,
        )
        self._cache[key] = found
        return found

    def _groups(
        self, X: NDArray[np.float64], has_nan: bool | None = None
    ) -> list[tuple[_Marginal, NDArray[np.intp] | None]]:
        """Rows of ``X`` grouped by missing pattern: ``(marginal, row indices or None for all rows)``.

        ``has_nan=False`` (the caller knows every bearing is seen) skips the scan.
        """
        if has_nan is False:
            full = self._cache.get(self._all_seen_key)
            return [(full if full is not None else self.marginal(np.ones(X.shape[1], dtype=bool)), None)]
        nan = np.isnan(X)
        if not nan.any():
            return [(self.marginal(~nan[0]), None)]
        patterns, inverse = np.unique(~nan, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        return [(self.marginal(patterns[g]), np.flatnonzero(inverse == g)) for g in range(patterns.shape[0])]

    def score(
        self, X: NDArray[np.float64], output: Output = "joint", has_nan: bool | None = None
    ) -> NDArray[np.float64]:
        """Score bearing vectors against every cell, ``(m, K)``.

        Args:
            X: ``(m, L)`` bearings (radians, any real value; NaN = unseen), each
                row seeing at least one landmark.
            output: ``"joint"`` for ``log p(x | cell) + log prior``,
                ``"log_proba"`` / ``"proba"`` for the posterior (log-sum-exp
                normalised).  Unusable cells get ``-inf`` (probability 0).
            has_nan: ``False`` when the caller knows no bearing is NaN (skips a scan).
        """
        m, K = X.shape[0], self.n_cells
        full = self.cols.size == K
        out = np.empty((m, K)) if full else np.full((m, K), 0.0 if output == "proba" else -np.inf)
        for marg, rows in self._groups(X, has_nan):
            n = m if rows is None else rows.size
            for start in range(0, n, BLOCK_ROWS):
                stop = min(start + BLOCK_ROWS, n)
                if rows is None:
                    sub = X[start:stop] if marg.all_seen else X[start:stop, marg.idx]
                else:
                    sub = X[np.ix_(rows[start:stop], marg.idx)]
                z = self._joint_block(sub, marg)  # (U, B): cells along rows keeps the reductions fast
                _normalise(z, output)
                if rows is None:
                    if full:
                        out[start:stop] = z.T
                    else:
                        out[start:stop, self.cols] = z.T
                elif full:
                    out[rows[start:stop]] = z.T
                else:
                    out[np.ix_(rows[start:stop], self.cols)] = z.T
        return out

    def _joint_block(self, sub: NDArray[np.float64], marg: _Marginal) -> NDArray[np.float64]:
        """``log p(x | cell) + log prior``, ``(U, B)``, of one block of fully seen sub-vectors ``sub`` ``(B, s)``."""
        if sub.shape[0] == 1:
            return self._joint_one(sub[0], marg)
        y, feats = _chart_features(sub, marg)
        z = marg.joint_weights_t @ feats
        unsafe = _unsafe_rows(y, marg)
        if unsafe.size:
            z[:, unsafe] = self._joint_direct(sub[unsafe], marg)
        return z

    def _joint_direct(self, sub: NDArray[np.float64], marg: _Marginal) -> NDArray[np.float64]:
        """``log p(x | cell) + log prior``, ``(U, u)``, by wrapping every residual (rows that may wrap)."""
        cols = self.cols
        r = wrap(sub[:, None, :] - marg.mean[None, cols, :])  # (u, U, s)
        d2 = np.einsum("uki,kij,ukj->ku", r, marg.precision[cols], r)
        return marg.joint_const[:, None] - 0.5 * d2

    def _joint_one(self, x: NDArray[np.float64], marg: _Marginal) -> NDArray[np.float64]:
        """:meth:`_joint_block` for a single vector ``x`` ``(s,)``, with fewer, smaller numpy calls."""
        y = x - marg.centre
        y -= TWO_PI * np.rint(y * (1.0 / TWO_PI))
        if (np.abs(y) >= marg.bound).any():
            r = wrap(x - marg.mean[self.cols])  # (U, s)
            d2 = np.einsum("ki,kij,kj->k", r, marg.precision[self.cols], r)
            return (marg.joint_const - 0.5 * d2)[:, None]
        feats = np.concatenate((y[marg.pairs[0]] * y[marg.pairs[1]], y, _ONE))
        return (marg.joint_weights_t @ feats)[:, None]

    def squared_distances(self, X: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Squared Mahalanobis distances under each cell's (marginal) Gaussian, direct path.

        Args:
            X: ``(m, L)`` bearings, NaN = unseen, every row seeing at least one landmark.

        Returns:
            ``(d2 (m, K), log_norm (m, K))``: the quadratic forms and the
            Gaussian log-normalisers of the marginal each row is scored with.
        """
        m = X.shape[0]
        d2 = np.empty((m, self.n_cells))
        log_norm = np.empty((m, self.n_cells))
        for marg, rows in self._groups(X):
            target = slice(None) if rows is None else rows
            sub = X[:, marg.idx] if rows is None else X[np.ix_(rows, marg.idx)]
            r = wrap(sub[:, None, :] - marg.mean[None, :, :])  # (m, K, s)
            d2[target] = np.einsum("mki,kij,mkj->mk", r, marg.precision, r)
            log_norm[target] = marg.log_norm
        return d2, log_norm


@dataclass(frozen=True)
class _FusedMarginal:
    """One missing pattern's weights for scoring a measure and the Mahalanobis measure with one product.

    ``weights_t @ features`` gives ``(R, B)`` joint log-likelihoods of the usable cells: the
    measure's ``U`` rows first, then (unless the measure is the Mahalanobis one) the
    Mahalanobis measure's ``U`` rows.
    """

    measure: _Marginal
    mahalanobis: _Marginal
    weights_t: NDArray[np.float64]  # (U, n_features) or (2U, n_features)
    maha_rows: slice  # rows of weights_t that belong to the Mahalanobis measure
    # the same rows for the direct path of the compiled kernel (chart_kernel.score_rows)
    means: NDArray[np.float64]  # (R, s) cell means of the usable cells, rad
    precisions: NDArray[np.float64]  # (R, s, s) rad⁻²
    joint_const: NDArray[np.float64]  # (R,) log-normaliser plus log prior
    cols: NDArray[np.intp]  # (U,) the usable cells among all K
    n_cells: int  # K
    # all of it packed for the compiled kernels (chart_kernel.pack_pattern): built once, passed on every query
    packed: tuple[NDArray[np.float64], NDArray[np.intp]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = self.measure
        packed = pack_pattern(
            m.idx,
            m.centre,
            m.bound,
            m.pairs,
            self.weights_t,
            self.means,
            self.precisions,
            self.joint_const,
            self.maha_rows.start,
            self.cols,
            self.n_cells,
        )
        object.__setattr__(self, "packed", packed)

    @property
    def shared(self) -> bool:
        """Whether the measure is the Mahalanobis one (one block of rows serves both)."""
        return self.maha_rows.start == 0

    @property
    def n_usable(self) -> int:
        """Number ``U`` of usable cells (rows per measure)."""
        return self.maha_rows.stop - self.maha_rows.start


class FusedScores(NamedTuple):
    """Scores of ``m`` vectors under one measure plus their Mahalanobis best cell and distance.

    A named tuple: built for every localize query, where a frozen dataclass's
    ``__init__`` costs a microsecond.

    Attributes:
        scores: ``(m, K)`` the measure's output (joint, log posterior or posterior).
        best: ``(m,)`` 0-based index of the most probable cell under the Mahalanobis measure.
        d2_best: ``(m,)`` squared Mahalanobis distance to that cell (over the seen landmarks).
    """

    scores: NDArray[np.float64]
    best: NDArray[np.intp]
    d2_best: NDArray[np.float64]


#: rows of one missing pattern: (their indices, or None for every row; the pattern's weights; their seen bearings)
_RowGroup = tuple[list[int] | None, _FusedMarginal, NDArray[np.float64]]


@dataclass(frozen=True)
class FusedScorer:
    """Score with ``measure`` and find the Mahalanobis best cell and distance in one pass.

    Localising needs both the chosen measure's posterior and, for the unknown-place
    test, the squared Mahalanobis distance to the Mahalanobis measure's best cell.
    Both measures share the cells, the chart and hence the features of every vector
    (same means, same usable cells), so one matrix product of the stacked weights
    gives both joint log-likelihoods; the distance to the best cell is read back
    from its joint log-likelihood (``d² = 2 (log_norm + log prior - joint)``), so the
    unknown test costs no further pass.  Equal to :meth:`GaussianCells.score` plus
    :meth:`GaussianCells.squared_distances` up to rounding.

    Attributes:
        measure: the scorer of the chosen measure.
        mahalanobis: the Mahalanobis measure's scorer (may be ``measure`` itself).
    """

    measure: GaussianCells
    mahalanobis: GaussianCells
    _cache: dict[bytes, _FusedMarginal] = field(init=False, repr=False, default_factory=dict)

    _all_seen_key: bytes = field(init=False, repr=False)

    def __post_init__(self) -> None:
        a, b = self.measure, self.mahalanobis
        if not (np.array_equal(a.cols, b.cols) and np.array_equal(a.centre, b.centre) and a.mean.shape == b.mean.shape):
            raise ValueError("fused scorers must share their cells and chart centre")
        object.__setattr__(self, "_all_seen_key", a._all_seen_key)

    def _fused(self, key: bytes) -> _FusedMarginal:
        """The stacked weights of a missing pattern, cached per pattern.

        ``key`` is the pattern's cache key: the bytes of its ``(L,)`` bool array of
        seen landmarks (``seen.tobytes()``; ``_all_seen_key`` for every landmark).
        """
        found = self._cache.get(key)
        if found is not None:
            return found
        seen = np.frombuffer(key, dtype=np.bool_).copy()
        m = self.measure.marginal(seen)
        h = self.mahalanobis.marginal(seen)
        U = m.joint_weights_t.shape[0]
        cols = self.measure.cols
        parts = [m] if self.measure is self.mahalanobis else [m, h]
        weights_t = np.ascontiguousarray(np.vstack([p.joint_weights_t for p in parts]))
        found = _FusedMarginal(
            m,
            h,
            weights_t,
            slice(0, U) if len(parts) == 1 else slice(U, 2 * U),
            means=np.ascontiguousarray(np.vstack([p.mean[cols] for p in parts])),
            precisions=np.ascontiguousarray(np.concatenate([p.precision[cols] for p in parts])),
            joint_const=np.ascontiguousarray(np.concatenate([p.joint_const for p in parts])),
            cols=cols,
            n_cells=self.measure.n_cells,
        )
        self._cache[key] = found
        return found

    def score(self, X: NDArray[np.float64], output: Output = "proba", has_nan: bool | None = None) -> FusedScores:
        """Score ``X`` ``(m, L)`` (radians, NaN = unseen; each row sees a landmark); see the class docs.

        ``output`` is as for :meth:`GaussianCells.score`; ``has_nan=False`` when the
        caller knows no bearing is NaN (skips a scan).
        """
        if X.shape[0] == 1:
            return self._score_one(X[0], output)
        m, K = X.shape[0], self.measure.n_cells
        cols = self.measure.cols
        full = cols.size == K
        out = np.empty((m, K)) if full else np.full((m, K), 0.0 if output == "proba" else -np.inf)
        best = np.empty(m, dtype=np.intp)
        d2_best = np.empty(m)
        L = X.shape[1]
        for marg, rows in self.measure._groups(X, has_nan):
            seen = np.zeros(L, dtype=bool)
            seen[marg.idx] = True
            fm = self._fused(seen.tobytes())
            n = m if rows is None else rows.size
            for start in range(0, n, BLOCK_ROWS):
                stop = min(start + BLOCK_ROWS, n)
                if rows is None:
                    sub = X[start:stop] if marg.all_seen else X[start:stop, marg.idx]
                    target: slice | NDArray[np.intp] = slice(start, stop)
                else:
                    target = rows[start:stop]
                    sub = X[np.ix_(rows[start:stop], marg.idx)]
                if n <= KERNEL_ROWS:
                    block = self._kernel_block(np.ascontiguousarray(sub), fm, output)
                    out[target], best[target], d2_best[target] = block
                    continue
                z, zh = self._joint_block(sub, fm)
                b = np.argmax(zh, axis=0)  # read zh before normalising z, which may be a view of the same rows
                best[target] = cols[b]
                d2_best[target] = 2.0 * (fm.mahalanobis.joint_const[b] - zh[b, np.arange(b.size)])
                _normalise(z, output)
                if full:
                    out[target] = z.T
                elif rows is None:
                    out[target, cols] = z.T
                else:
                    out[np.ix_(rows[start:stop], cols)] = z.T
        return FusedScores(out, best, d2_best)

    def _joint_block(
        self, sub: NDArray[np.float64], fm: _FusedMarginal
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Joint log-likelihoods ``(U, B)`` of the measure and of the Mahalanobis measure, for ``sub`` ``(B, s)``.

        The two are views of the same rows when the measure is the Mahalanobis one.
        """
        y, feats = _chart_features(sub, fm.measure)
        z_all = fm.weights_t @ feats
        unsafe = _unsafe_rows(y, fm.measure)
        U = fm.measure.joint_weights_t.shape[0]
        z, zh = z_all[:U], z_all[fm.maha_rows]
        if unsafe.size:
            z[:, unsafe] = self.measure._joint_direct(sub[unsafe], fm.measure)
            if not fm.shared:
                zh[:, unsafe] = self.mahalanobis._joint_direct(sub[unsafe], fm.mahalanobis)
        return z, zh

    def _kernel_block(
        self, sub: NDArray[np.float64], fm: _FusedMarginal, output: Output
    ) -> tuple[NDArray[np.float64], NDArray[np.intp], NDArray[np.float64]]:
        """``(scores (B, K), Mahalanobis best cell (B,), its d² (B,))`` of ``sub`` ``(B, s)`` (C order), compiled."""
        B = sub.shape[0]
        out = np.empty((B, self.measure.n_cells))
        best = np.empty(B, dtype=np.intp)
        d2 = np.empty(B)
        fill = 0.0 if output == "proba" else -math.inf
        score_rows(sub, *fm.packed, MODES[output], fill, out, best, d2)
        return out, best, d2

    def _score_one(self, x: NDArray[np.float64], output: Output) -> FusedScores:
        """:meth:`score` of one vector ``x`` ``(L,)`` through :meth:`score_rows`."""
        return self.score_rows([x.tolist()], output)

    def _row_groups(self, rows: list[list[float]]) -> list[_RowGroup]:
        """``rows`` grouped by missing pattern: ``(their indices, or None for all, the pattern's weights, (B, s))``.

        The sub-vectors hold each group's seen bearings, C order.  No numpy scan:
        a finite total means every row sees every landmark (the usual case, one group).
        """
        total = sum([sum(x) for x in rows])
        if total == total:  # a sum that is a number: no NaN, every landmark seen
            return [(None, self._fused(self._all_seen_key), np.array(rows))]
        patterns: dict[bytes, list[int]] = {}
        for i, x in enumerate(rows):  # the cache key of each row's missing pattern (bool_ array bytes)
            patterns.setdefault(bytes([v == v for v in x]), []).append(i)
        groups: list[_RowGroup] = []
        for key, idx in patterns.items():
            fm = self._fused(key)
            if fm.measure.all_seen:
                sub = np.array([rows[i] for i in idx])
            else:
                sub = np.array([[v for v in rows[i] if v == v] for i in idx])
            groups.append((idx if len(patterns) > 1 else None, fm, sub))
        return groups

    def score_rows(self, rows: list[list[float]], output: Output = "proba") -> FusedScores:
        """:meth:`score` of a few vectors given as plain floats, every pattern group through the compiled kernel.

        ``rows`` holds ``m`` vectors of ``L`` bearings (radians, NaN = unseen, each
        seeing a landmark), for instance the queries of one network request or of a
        few waiting ones.  The rows are grouped by missing pattern in Python (no
        numpy scan) and each group is one kernel call, so a row's scores equal,
        bit for bit, what it gets alone or in any other small group; they equal the
        numpy path of :meth:`score` (groups over ``KERNEL_ROWS`` rows) up to rounding.
        """
        groups = self._row_groups(rows)
        if len(groups) == 1:
            return FusedScores(*self._kernel_block(groups[0][2], groups[0][1], output))
        out = np.empty((len(rows), self.measure.n_cells))
        best = np.empty(len(rows), dtype=np.intp)
        d2_best = np.empty(len(rows))
        for idx, fm, sub in groups:
            out[idx], best[idx], d2_best[idx] = self._kernel_block(sub, fm, output)
        return FusedScores(out, best, d2_best)

    def all_seen_locator(self, thresholds: NDArray[np.float64], *, direct: bool = False) -> Locate:
        """The compiled call that writes what a localize answer needs of each row that sees every landmark.

        It is :func:`~service.core.chart_kernel.locate_rows` with this scorer's
        all-seen weights and ``thresholds`` bound (a ``functools.partial``: no Python
        frame per call), called as ``locate(raw, deg, centres, out)`` and returning
        the number of rows left with cell ``-1`` (a NaN or an infinity in them: for
        :meth:`locate_pattern_rows`).  A row's answer does not depend on the others,
        and is bit for bit ``score_rows`` of its radians in ``proba`` mode,
        ``numpy.argmax`` of that, its :func:`~service.core.chart_kernel.weighted_centres`
        and its unknown test.

        Args:
            thresholds: ``(L + 1,)`` squared distance beyond which a vector seeing ``s`` landmarks is unknown.

        The call's arguments: ``raw`` ``(m, L)`` C-ordered bearings as sent (radians
        or degrees, NaN = unseen); ``deg`` ``(m,)`` whether each row is in degrees;
        ``centres`` ``(K, d)`` C-ordered cell centres, metres; ``out``
        ``(m, K + d + 2)``, written per row with the posterior, the weighted centre,
        the 0-based most probable cell and the unknown flag (1.0 / 0.0).

        ``direct=True`` binds the kernel's compiled entry point instead of its
        dispatcher (:func:`~service.core.chart_kernel.direct_entry`): no argument
        typing per call, for a caller that builds every argument with exactly those
        dtypes, dimensions and C order.
        """
        kernel = direct_entry(locate_rows) if direct else locate_rows
        return partial(kernel, *self._fused(self._all_seen_key).packed, thresholds)

    def locate_pattern_rows(
        self,
        raw: NDArray[np.float64],
        deg: NDArray[np.bool_],
        rows: NDArray[np.intp],
        centres: NDArray[np.float64],
        thresholds: NDArray[np.float64],
        out: NDArray[np.float64],
    ) -> None:
        """What :meth:`all_seen_locator`'s call writes, for the rows ``rows`` of ``raw``, which miss landmarks:
        one compiled call per pattern.

        Each of those rows must be finite or NaN and see a landmark (the caller checks).
        """
        seen = ~np.isnan(raw[rows])
        patterns: dict[bytes, list[int]] = {}
        for i, row in zip(rows.tolist(), seen, strict=True):
            patterns.setdefault(row.tobytes(), []).append(i)
        for key, idx in patterns.items():
            fm = self._fused(key)
            block = np.empty((len(idx), out.shape[1]))
            locate_rows(*fm.packed, thresholds, raw[idx], deg[idx], centres, block)
            out[idx] = block
