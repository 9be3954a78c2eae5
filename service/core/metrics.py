"""The three similarity measures as per-cell Gaussian log-likelihoods: the numpy reference path.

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
Marginals are factored once per missing pattern and cached (:class:`Pattern`).

Speed: for rows with every bearing within a safe band of a per-landmark chart
centre ``c`` (so that no residual can wrap), ``wrap(x - mu_i) = y - delta_i``
with ``y = wrap(x - c)`` and ``delta_i = wrap(mu_i - c)``, and the quadratic
form of every cell is one matrix product of the features
``[y_j y_l (j <= l), y_j, 1]`` with precomputed weights.  Other rows wrap each
residual, then take the quadratic form; both give the same numbers up to rounding.

This is the one vectorised path (training, evaluation, batches, and the oracle
the compiled per-query path, :mod:`service.core.locate`, is tested against):
:meth:`GaussianCells.score` and :meth:`GaussianCells.best_distance` share one
block loop (:meth:`GaussianCells._joint_blocks`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .angles import TWO_PI, circular_mean, wrap
from .chart_kernel import EXP_FLOOR

LOG_2PI = math.log(2.0 * math.pi)

#: rows scored per block: large enough that numpy's per-call cost is spread, small enough that a block's
#: features and scores stay in cache.  Of 1024-8192, 3072 measured fastest here (bench.core: 14.9 M vectors/s
#: against 12.8 M at 2048 and 14.3 M at 4096); 8192 was up to 3x slower on a loaded machine, its
#: (U, F) @ (F, B) product being split over OpenBLAS threads
BLOCK_ROWS = 3072

Output = Literal["joint", "log_proba", "proba"]

_INV_TWO_PI = 1.0 / TWO_PI
_FLOOR_ROW = np.full(BLOCK_ROWS, EXP_FLOOR)
_FLOOR_ROW.flags.writeable = False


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
class Pattern:
    """One missing pattern's marginal Gaussians: everything needed to score rows that see ``idx``.

    ``K`` is all cells, ``U`` the usable ones (columns ``cols`` of the scorer), ``s`` the
    seen landmarks, ``F = s (s + 1) / 2 + s + 1`` the chart features.

    Attributes:
        idx: ``(s,)`` the seen landmarks.
        all_seen: whether ``idx`` is every landmark.
        mean: ``(K, s)`` cell means, rad.
        precision: ``(K, s, s)`` inverse marginal covariances, rad⁻².
        joint_weights_t: ``(U, F)``: ``joint_weights_t @ features`` is ``log p(x | cell) + log prior``.
        joint_const: ``(U,)`` log-normaliser plus log prior of the usable cells (the joint at zero distance).
        ceiling: ``max(joint_const)``, an upper bound of every row's joint under every usable cell.
        block_weights: ``(U4, F)`` the block loop's copy of ``joint_weights_t``, padded with zero rows to
            ``U4``, a multiple of 4 (OpenBLAS's kernel then skips its slower edge case: 47 instead of
            56 µs for 15 cells and 3,072 rows here).
        block_shifted: ``(U4, F)`` the same less ``ceiling`` (the product's first ``U`` rows are then <= 0).
        pairs: the ``(s (s + 1) / 2,)`` landmark pairs ``j <= l`` of the quadratic features, twice: the
            ``s`` squares first, then the products ``j < l`` (features ``[y_j y_l, y_j, 1]`` in that order).
        centre: ``(s,)`` chart centre of the seen landmarks, rad.
        bound: ``(s,)`` while every ``|wrap(x_j - centre_j)|`` stays below this, no residual wraps.
    """

    idx: NDArray[np.intp]
    all_seen: bool
    mean: NDArray[np.float64]
    precision: NDArray[np.float64]
    joint_weights_t: NDArray[np.float64]
    joint_const: NDArray[np.float64]
    ceiling: float
    block_weights: NDArray[np.float64]
    block_shifted: NDArray[np.float64]
    pairs: tuple[NDArray[np.intp], NDArray[np.intp]]
    centre: NDArray[np.float64]
    bound: NDArray[np.float64]
    centre_col: NDArray[np.float64] = field(init=False, repr=False)  # (s, 1) view of centre
    bound_sq_col: NDArray[np.float64] = field(init=False, repr=False)  # (s, 1) squared bound (0 where none)

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_col", self.centre[:, None])
        object.__setattr__(self, "bound_sq_col", np.square(np.maximum(self.bound, 0.0))[:, None])


def _normalise(z: NDArray[np.float64], output: Output, out: NDArray[np.float64]) -> None:
    """Write ``output`` of the joint log-likelihoods ``z`` ``(U, B)`` (cells along axis 0) into ``out`` ``(B, U)``.

    ``z`` is overwritten.  The last step writes the transpose, so the result costs
    no separate transposing copy.  Log-probabilities are clipped at
    :data:`~service.core.chart_kernel.EXP_FLOOR` before ``exp`` (below about -708
    ``exp`` is subnormal and several times slower); that changes a probability
    below 1e-304 by less than 1e-304.
    """
    dest = out.T  # (U, B) view: numpy then walks z in its own order, which is faster than walking out's
    if output == "joint":
        np.copyto(dest, z)
        return
    z -= z.max(axis=0)
    np.maximum(z, _FLOOR_ROW[: z.shape[1]], out=z)  # a row, not a scalar: numpy's faster loop here
    if output == "proba":
        np.exp(z, out=z)
        np.multiply(z, np.reciprocal(z.sum(axis=0)), out=dest)
    else:
        np.subtract(z, np.log(np.exp(z).sum(axis=0)), out=dest)


def _normalise_shifted(z: NDArray[np.float64], out: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Posterior probabilities from joints already shifted below zero (``z`` ``(U, B)``, overwritten) into ``out``
    ``(B, U)``; returns ``(B,)`` the columns left to :func:`_normalise` (their posterior is not written right).

    ``z`` is ``joint - ceiling`` (:attr:`Pattern.ceiling`), so ``exp`` cannot
    overflow, and no column maximum is needed: two passes over the block fewer
    than :func:`_normalise`.  A column is kept when its sum of ``exp`` is at least
    :data:`SHIFTED_MIN_SUM` (its best cell within 100 of the ceiling in log
    units); there the clip at ``EXP_FLOOR`` changes a probability below 1e-260 by
    less than 1e-260.  The other columns (rows far from every cell) must be
    normalised from their maximum.
    """
    np.maximum(z, _FLOOR_ROW[: z.shape[1]], out=z)
    np.exp(z, out=z)
    total = z.sum(axis=0)
    np.multiply(z, np.reciprocal(total), out=out.T)
    return np.asarray(total < SHIFTED_MIN_SUM)


#: the least ``sum(exp(joint - ceiling))`` of a column that :func:`_normalise_shifted` normalises itself
SHIFTED_MIN_SUM = math.exp(-100.0)


@dataclass(frozen=True)
class GaussianCells:
    """One measure's per-cell Gaussians over wrapped bearing residuals, with priors, ready to score.

    Attributes (``K`` cells, ``L`` landmarks):
        mean: ``(K, L)`` circular mean bearings, radians.
        cov: ``(K, L, L)`` covariance of each cell's Gaussian, rad².
        usable: ``(K,)`` cells that may be predicted; the others score ``-inf``.
        log_prior: ``(K,)`` log prior of each cell.
        reg: ridge added to every (sub-)covariance diagonal, rad².
        centre: ``(L,)`` the chart centre (circular mean of the usable cells' means), rad.
        cols: ``(U,)`` the usable cells.

    Immutable but for a cache of :class:`Pattern` per missing pattern, filled on
    first use; concurrent readers may at worst factor the same marginal twice.
    """

    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    usable: NDArray[np.bool_]
    log_prior: NDArray[np.float64]
    reg: float
    centre: NDArray[np.float64] = field(init=False, repr=False)
    cols: NDArray[np.intp] = field(init=False, repr=False)
    _cache: dict[bytes, Pattern] = field(init=False, repr=False, default_factory=dict)
    _all_seen: Pattern = field(init=False, repr=False)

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
        object.__setattr__(self, "_all_seen", self.marginal(np.ones(L, dtype=np.bool_)))

    @property
    def n_cells(self) -> int:
        """Number of cells ``K``."""
        return int(self.mean.shape[0])

    def marginal(self, seen: NDArray[np.bool_]) -> Pattern:
        """The marginal Gaussians over the landmarks flagged in ``seen`` (``(L,)`` bool), cached per pattern."""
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
        # the squares first (features[:s] = y_j², which the no-wrap test reads), then the products j < l
        upper = np.triu_indices(s, 1)
        iu = (np.concatenate([np.arange(s), upper[0]]), np.concatenate([np.arange(s), upper[1]]))
        twice_off = np.where(iu[0] == iu[1], 1.0, 2.0)
        p_delta = np.einsum("kij,kj->ki", precision, delta)
        # features @ d2_weights = squared Mahalanobis distance, (F, K)
        d2_weights = np.empty((iu[0].size + s + 1, self.n_cells))
        d2_weights[: iu[0].size] = (precision[:, iu[0], iu[1]] * twice_off).T
        d2_weights[iu[0].size : -1] = -2.0 * p_delta.T
        d2_weights[-1] = np.einsum("ki,ki->k", delta, p_delta)
        joint_const = log_norm[self.cols] + self.log_prior[self.cols]
        joint_weights = -0.5 * d2_weights[:, self.cols]
        joint_weights[-1] += joint_const
        active = np.abs(delta[self.cols]) if self.cols.size else np.zeros((1, s))
        ceiling = float(joint_const.max()) if joint_const.size else 0.0
        block_weights = np.zeros((-(-self.cols.size // 4) * 4, joint_weights.shape[0]))
        block_weights[: self.cols.size] = joint_weights.T
        block_shifted = block_weights.copy()
        block_shifted[: self.cols.size, -1] -= ceiling
        found = Pattern(
            idx=idx,
            all_seen=bool(seen.all()),
            mean=mean,
            precision=precision,
            joint_weights_t=np.ascontiguousarray(joint_weights.T),
            joint_const=joint_const,
            ceiling=ceiling,
            block_weights=block_weights,
            block_shifted=block_shifted,
            pairs=(iu[0], iu[1]),
            centre=centre,
            bound=np.pi - active.max(axis=0) - 1e-9,
        )
        self._cache[key] = found
        return found

    def _groups(self, X: NDArray[np.float64], has_nan: bool) -> list[tuple[Pattern, NDArray[np.intp] | None]]:
        """Rows of ``X`` grouped by missing pattern: ``(pattern, row indices or None for all rows)``.

        ``has_nan=False`` (the caller's validation found no NaN) skips the scan.
        """
        if not has_nan:
            return [(self._all_seen, None)]
        seen = ~np.isnan(X)
        patterns, inverse = np.unique(seen, axis=0, return_inverse=True)
        if patterns.shape[0] == 1:
            return [(self.marginal(patterns[0]), None)]
        order = np.argsort(inverse.ravel(), kind="stable")
        bounds = np.searchsorted(inverse.ravel()[order], np.arange(patterns.shape[0] + 1))
        return [(self.marginal(patterns[g]), order[bounds[g] : bounds[g + 1]]) for g in range(patterns.shape[0])]

    def _joint_blocks(
        self, X: NDArray[np.float64], has_nan: bool, shifted: bool = False
    ) -> Iterator[tuple[slice | NDArray[np.intp], Pattern, NDArray[np.float64]]]:
        """The one block loop: ``(rows, pattern, joint)`` per block of at most :data:`BLOCK_ROWS` rows of ``X``.

        ``rows`` are the block's rows of ``X`` (a slice or indices), ``joint`` ``(U, B)``
        their ``log p(x | cell) + log prior`` under the usable cells (cells along axis
        0 keeps the reductions over cells fast), less the pattern's ``ceiling`` when
        ``shifted``; a fresh array the consumer may overwrite.
        """
        for pattern, rows in self._groups(X, has_nan):
            n = X.shape[0] if rows is None else rows.size
            for start in range(0, n, BLOCK_ROWS):
                stop = min(start + BLOCK_ROWS, n)
                target = slice(start, stop) if rows is None else rows[start:stop]
                yield target, pattern, self._joint(self._seen_part(X, target, pattern), pattern, shifted)

    @staticmethod
    def _seen_part(X: NDArray[np.float64], rows: slice | NDArray[np.intp], pattern: Pattern) -> NDArray[np.float64]:
        """The ``(B, s)`` seen bearings of ``X``'s ``rows`` (all of which have ``pattern``)."""
        if isinstance(rows, slice):
            return X[rows] if pattern.all_seen else X[rows, pattern.idx]
        return X[np.ix_(rows, pattern.idx)]

    def _joint(self, sub: NDArray[np.float64], pattern: Pattern, shifted: bool = False) -> NDArray[np.float64]:
        """``log p(x | cell) + log prior`` ``(U, B)`` of a block of fully seen sub-vectors ``sub`` ``(B, s)``,
        less ``pattern.ceiling`` when ``shifted``."""
        pj, pk = pattern.pairs
        weights = pattern.block_shifted if shifted else pattern.block_weights
        n_pairs, s, B = pj.size, sub.shape[1], sub.shape[0]
        feats = np.empty((weights.shape[1], B))  # [y_j y_l (squares first), y_j, 1], (F, B)
        feats[-1] = 1.0
        y = feats[n_pairs : n_pairs + s]  # (s, B) chart coordinates, written in place
        np.subtract(sub.T, pattern.centre_col, out=y)
        turns = np.rint(y * _INV_TWO_PI)
        turns *= TWO_PI
        y -= turns
        if B <= 64:
            np.multiply(y[pj], y[pk], out=feats[:n_pairs])
        else:  # row by row beats fancy indexing on long rows
            for f, (j, k) in enumerate(zip(pj.tolist(), pk.tolist(), strict=True)):
                np.multiply(y[j], y[k], out=feats[f])
        z = (weights @ feats)[: self.cols.size]  # the padding rows' products are dropped (a contiguous view)
        outside = feats[:s] >= pattern.bound_sq_col  # |y_j| >= bound_j: a residual may wrap
        if outside.any():  # wrap each residual of those rows, then the quadratic form
            unsafe = np.flatnonzero(outside.any(axis=0))
            r = wrap(sub[unsafe][:, None, :] - pattern.mean[None, self.cols, :])  # (u, U, s)
            d2 = np.einsum("uki,kij,ukj->ku", r, pattern.precision[self.cols], r)
            const = pattern.joint_const - pattern.ceiling if shifted else pattern.joint_const
            z[:, unsafe] = const[:, None] - 0.5 * d2
        return z

    def score(self, X: NDArray[np.float64], output: Output, has_nan: bool) -> NDArray[np.float64]:
        """Score bearing vectors against every cell, ``(m, K)``.

        Args:
            X: ``(m, L)`` bearings (radians, any real value; NaN = unseen), each
                row seeing at least one landmark.
            output: ``"joint"`` for ``log p(x | cell) + log prior``,
                ``"log_proba"`` / ``"proba"`` for the posterior (log-sum-exp
                normalised).  Unusable cells get ``-inf`` (probability 0).
            has_nan: whether any bearing is NaN (``False`` skips the pattern scan).

        Returns a column-major (Fortran-ordered) array: the same numbers, laid out so that
        the blocks are written without a transposing copy.  ``"proba"`` is normalised from
        the joints shifted by the pattern's ceiling (:func:`_normalise_shifted`), and from
        each row's maximum for the rows far from every cell.
        """
        m, K = X.shape[0], self.n_cells
        cols = self.cols
        full = cols.size == K
        # column-major: each block's (U, B) result is then written row by row into contiguous memory
        # (a row-major result takes a transposing copy, about 8 % of a batch's time)
        out = np.empty((m, K), order="F") if full else np.full((m, K), 0.0 if output == "proba" else -np.inf, order="F")
        shifted = output == "proba"
        for rows, pattern, z in self._joint_blocks(X, has_nan, shifted):
            in_place = full and isinstance(rows, slice)
            block = out[rows] if in_place else np.empty((z.shape[1], z.shape[0]), order="F")
            if shifted:
                far = _normalise_shifted(z, block)
                if far.any():
                    far_rows = (np.arange(rows.start, rows.stop) if isinstance(rows, slice) else rows)[far]
                    exact = np.empty((far_rows.size, z.shape[0]), order="F")
                    _normalise(self._joint(self._seen_part(X, far_rows, pattern), pattern), output, exact)
                    block[far] = exact
            else:
                _normalise(z, output, block)
            if in_place:
                continue
            if full:
                out[rows] = block
            elif isinstance(rows, slice):
                out[rows, cols] = block
            else:
                out[np.ix_(rows, cols)] = block
        return out

    def best_distance(self, X: NDArray[np.float64], has_nan: bool) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Each row's most probable cell and its squared Mahalanobis distance to it.

        Args:
            X: as for :meth:`score`.
            has_nan: as for :meth:`score`.

        Returns ``(best (m,) 0-based cell, d2 (m,))``: the first maximum of the joint
        log-likelihood, and ``d² = 2 (log-normaliser + log prior - joint)`` of that
        cell over the row's seen landmarks (dimensionless; rad² / rad²).
        """
        m = X.shape[0]
        best = np.empty(m, dtype=np.intp)
        d2 = np.empty(m)
        for rows, pattern, z in self._joint_blocks(X, has_nan):
            b = np.argmax(z, axis=0)
            best[rows] = self.cols[b]
            d2[rows] = 2.0 * (pattern.joint_const[b] - z[b, np.arange(b.size)])
        return best, d2
