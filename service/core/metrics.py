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
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .angles import circular_mean, wrap

LOG_2PI = math.log(2.0 * math.pi)

#: rows scored per block: keeps the temporaries in cache
BLOCK_ROWS = 8192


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


@dataclass(frozen=True)
class _Marginal:
    """One missing-pattern's marginal Gaussians: everything the scorer needs for rows seeing ``idx``."""

    idx: NDArray[np.intp]  # seen landmarks, (s,)
    mean: NDArray[np.float64]  # (K, s) rad
    precision: NDArray[np.float64]  # (K, s, s) rad⁻²
    log_norm: NDArray[np.float64]  # (K,) -0.5 * (s log 2pi + log|C_SS|)
    d2_weights: NDArray[np.float64]  # (n_features, K): features @ weights = squared Mahalanobis distance
    pairs: tuple[NDArray[np.intp], NDArray[np.intp]]  # upper-triangle indices of the features
    bound: NDArray[np.float64]  # (s,) |y_j| below this -> no residual wraps


@dataclass(frozen=True)
class GaussianCells:
    """Per-cell Gaussians over wrapped bearing residuals, ready to score.

    Attributes (``K`` cells, ``L`` landmarks):
        mean: ``(K, L)`` circular mean bearings, radians.
        cov: ``(K, L, L)`` covariance of each cell's Gaussian, rad².
        usable: ``(K,)`` cells that may be predicted; the others score ``-inf``.
        reg: ridge added to every (sub-)covariance diagonal, rad².
    """

    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    usable: NDArray[np.bool_]
    reg: float
    centre: NDArray[np.float64] = field(init=False, repr=False)
    _cache: dict[bytes, _Marginal] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        mean = np.where(self.usable[:, None], self.mean, np.nan)
        centre = circular_mean(mean, axis=0)
        object.__setattr__(self, "centre", np.where(np.isnan(centre), 0.0, centre))
        # Unusable cells get harmless numbers so the algebra stays finite; they are masked to -inf.
        L = self.mean.shape[1]
        safe_mean = np.where(self.usable[:, None], np.nan_to_num(self.mean), 0.0)
        safe_cov = np.where(self.usable[:, None, None], np.nan_to_num(self.cov), np.eye(L))
        object.__setattr__(self, "mean", safe_mean)
        object.__setattr__(self, "cov", safe_cov)

    @property
    def n_cells(self) -> int:
        """Number of cells ``K``."""
        return int(self.mean.shape[0])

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
        delta = wrap(mean - self.centre[idx])  # (K, s)
        iu = np.triu_indices(s)
        twice_off = np.where(iu[0] == iu[1], 1.0, 2.0)
        p_delta = np.einsum("kij,kj->ki", precision, delta)
        weights = np.empty((iu[0].size + s + 1, self.n_cells))
        weights[: iu[0].size] = (precision[:, iu[0], iu[1]] * twice_off).T
        weights[iu[0].size : -1] = -2.0 * p_delta.T
        weights[-1] = np.einsum("ki,ki->k", delta, p_delta)
        active = np.abs(delta[self.usable]) if self.usable.any() else np.zeros((1, s))
        bound = np.pi - active.max(axis=0) - 1e-9
        found = _Marginal(idx, mean, precision, log_norm, weights, (iu[0], iu[1]), bound)
        self._cache[key] = found
        return found

    def squared_distances(self, X: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Squared Mahalanobis distances under each cell's (marginal) Gaussian.

        Args:
            X: ``(m, L)`` wrapped bearings, NaN = unseen, every row seeing at least one landmark.

        Returns:
            ``(d2 (m, K), log_norm (m, K))``: the quadratic forms and the
            Gaussian log-normalisers of the marginal each row is scored with.
        """
        m = X.shape[0]
        d2 = np.empty((m, self.n_cells))
        log_norm = np.empty((m, self.n_cells))
        nan = np.isnan(X)
        if not nan.any():
            groups: list[tuple[NDArray[np.bool_], NDArray[np.intp] | None]] = [(~nan[0], None)]
        else:
            patterns, inverse = np.unique(~nan, axis=0, return_inverse=True)
            groups = [(patterns[g], np.flatnonzero(inverse.ravel() == g)) for g in range(patterns.shape[0])]
        for pattern, rows in groups:
            marg = self.marginal(pattern)
            sub = X[:, marg.idx] if rows is None else X[np.ix_(rows, marg.idx)]
            part = self._quadratic(sub, marg)
            if rows is None:
                d2[:] = part
                log_norm[:] = marg.log_norm
            else:
                d2[rows] = part
                log_norm[rows] = marg.log_norm
        return d2, log_norm

    def log_likelihood(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """``log p(x | cell)`` for each row of ``X`` (``(m, L)`` wrapped radians) and cell: ``(m, K)``."""
        d2, log_norm = self.squared_distances(X)
        out = log_norm - 0.5 * d2
        out[:, ~self.usable] = -np.inf
        return out

    def _quadratic(self, sub: NDArray[np.float64], marg: _Marginal) -> NDArray[np.float64]:
        """Squared distances ``(m, K)`` of fully seen sub-vectors ``sub`` (``(m, s)``)."""
        m = sub.shape[0]
        y = wrap(sub - self.centre[marg.idx])
        out = np.empty((m, self.n_cells))
        n_pairs = marg.pairs[0].size
        for start in range(0, m, BLOCK_ROWS):
            yb = y[start : start + BLOCK_ROWS]
            feats = np.empty((yb.shape[0], marg.d2_weights.shape[0]))
            np.multiply(yb[:, marg.pairs[0]], yb[:, marg.pairs[1]], out=feats[:, :n_pairs])
            feats[:, n_pairs:-1] = yb
            feats[:, -1] = 1.0
            out[start : start + yb.shape[0]] = feats @ marg.d2_weights
        unsafe = np.flatnonzero(np.any(np.abs(y) >= marg.bound, axis=1))
        if unsafe.size:
            r = wrap(sub[unsafe, None, :] - marg.mean[None, :, :])  # (u, K, s)
            out[unsafe] = np.einsum("uki,kij,ukj->uk", r, marg.precision, r)
        # The expanded form can round a true zero to a tiny negative number.
        np.maximum(out, 0.0, out=out)
        return out
