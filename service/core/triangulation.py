"""Bearing-only triangulation: each landmark's position from bearings taken at known positions.

A survey gives, for every row ``i``, a known position ``p_i`` (metres) and the
world-frame bearing ``b_ij`` of each landmark ``j`` it saw.  Each landmark is
fitted on its own:

1. **Linear start.**  Every sighting puts the landmark on a line,
   ``n_i . (l - p_i) = 0`` with ``n_i = (-sin b_i, cos b_i)``; the least-squares
   point of the lines, re-solved with Cauchy weights on the lines' perpendicular
   residuals (robust scale from their MAD) so gross outliers stop pulling it.
2. **Robust Gauss-Newton.**  IRLS on the *wrapped* angular residuals
   ``r_i = wrap(b_i - atan2(l - p_i))`` (Cauchy weights, tuning 2.385 of a MAD
   scale): the angle wrap is harmless and a point on the wrong side of a
   surveyor (the sign a line cannot see) costs pi, not 0.
3. **How well determined.**  ``cov = sigma^2 (J^T W J)^-1`` at the fit.  A landmark
   is *poorly determined*, and left out of localization, when it has fewer than
   :data:`MIN_SIGHTINGS` sightings, when its sight lines nearly all run one way
   (their RMS angle about the main direction below :data:`MIN_SPREAD_DEG`), or
   when its position uncertainty seen from the survey (major std over the median
   distance, radians) exceeds :data:`MAX_INDUCED` times the bearing noise: such
   a landmark would add more error to every bearing than the camera does.

The bearing noise ``sigma`` is estimated from all inlying residuals of the
determined landmarks together (:func:`robust_sigma`), never below
:data:`SIGMA_FLOOR`.  Robot-frame surveys with known headings are turned into
world bearings first (:func:`service.core.bearing_frames.to_world`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .angles import wrap
from .errors import InvalidInputError

#: fewest sightings for a landmark to be fitted at all
MIN_SIGHTINGS = 3
#: least RMS angle of the sight lines about their main direction, degrees
MIN_SPREAD_DEG = 1.0
#: most position uncertainty, as a bearing error seen from the survey, in units of the bearing noise
MAX_INDUCED = 0.5
#: the smallest bearing noise the model assumes, radians (noise-free surveys give ~1e-16)
SIGMA_FLOOR = 1e-4
#: Cauchy tuning constant (95 % efficiency at the normal)
CAUCHY_C = 2.385
#: MAD -> standard deviation at the normal
MAD_SCALE = 1.482602218505602
_TRIM = 2.5
# E[r^2 | |r| < c] / sigma^2 at the normal, c = _TRIM
_TRIM_FACTOR = 1.0 - 2.0 * _TRIM * math.exp(-0.5 * _TRIM**2) / math.sqrt(2 * math.pi) / math.erf(_TRIM / math.sqrt(2))


@dataclass(frozen=True)
class LandmarkFit:
    """One landmark's triangulation.

    Attributes:
        position: ``(2,)`` metres (NaN when it could not be fitted).
        information: ``(2, 2)`` ``J^T W J`` at the fit, rad⁻² m⁻² before the noise scale
            (zeros when not fitted); the covariance is ``sigma^2`` times its inverse.
        sightings: rows that saw it.
        inliers: sightings whose residual lies within 3 robust scales.
        spread_deg: RMS angle of its sight lines about their main direction, degrees.
        median_distance: median distance from the surveyed positions, metres.
        residuals: ``(sightings,)`` wrapped angular residuals at the fit, radians.
        weights: ``(sightings,)`` the final robust weights in ``[0, 1]``.
        why: why it is not usable (``None``: it was fitted; the noise test comes later).
    """

    position: NDArray[np.float64]
    information: NDArray[np.float64]
    sightings: int
    inliers: int
    spread_deg: float
    median_distance: float
    residuals: NDArray[np.float64]
    weights: NDArray[np.float64]
    why: str | None


def robust_sigma(residuals: NDArray[np.float64]) -> float:
    """The noise std of (mostly normal) residuals with outliers: MAD first, then the RMS of those within
    2.5 MADs, corrected for the trimming.  NaN for no residuals."""
    r = np.abs(residuals[np.isfinite(residuals)])
    if r.size == 0:
        return math.nan
    mad = MAD_SCALE * float(np.median(r))
    if not mad > 0:
        return mad
    inside = r[r < _TRIM * mad]
    return math.sqrt(float(np.mean(inside**2)) / _TRIM_FACTOR) if inside.size else mad


def _cauchy(r: NDArray[np.float64], scale: float) -> NDArray[np.float64]:
    return np.asarray(1.0 / (1.0 + (r / (CAUCHY_C * scale)) ** 2))


def _mad(r: NDArray[np.float64], floor: float) -> float:
    return max(MAD_SCALE * float(np.median(np.abs(r))), floor)


def _linear_point(p: NDArray[np.float64], n: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The weighted least-squares point of the lines ``n_i . (l - p_i) = 0``; ``None`` when they are parallel."""
    N = np.einsum("i,ij,ik->jk", w, n, n)
    rhs = np.einsum("i,ij,ik,ik->j", w, n, n, p)
    det = N[0, 0] * N[1, 1] - N[0, 1] ** 2
    if not det > 1e-12 * np.trace(N) ** 2:
        return None
    return np.linalg.solve(N, rhs)


def _jacobian(l: NDArray[np.float64], p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bearings ``atan2(l - p_i)`` ``(m,)`` and their derivative with respect to ``l`` ``(m, 2)``."""
    d = l[None, :] - p
    d2 = np.einsum("ij,ij->i", d, d)
    theta = np.arctan2(d[:, 1], d[:, 0])
    J = np.column_stack((-d[:, 1] / d2, d[:, 0] / d2))
    return theta, J


def triangulate(positions: NDArray[np.float64], bearings: NDArray[np.float64], *, max_iter: int = 50) -> LandmarkFit:
    """Fit one landmark from world bearings ``(m,)`` (radians, NaN = unseen) taken at ``positions`` ``(m, 2)``
    (metres); see the module docs.  The noise test (:data:`MAX_INDUCED`) is left to :func:`triangulate_all`."""
    seen = np.isfinite(bearings)
    p = np.asarray(positions, dtype=np.float64)[seen]
    b = wrap(np.asarray(bearings, dtype=np.float64)[seen])
    m = int(b.size)
    nan2 = np.full(2, np.nan)
    empty = np.zeros(0)

    def failed(why: str, spread: float = math.nan) -> LandmarkFit:
        return LandmarkFit(nan2, np.zeros((2, 2)), m, 0, spread, math.nan, empty, empty, why)

    if m < MIN_SIGHTINGS:
        return failed(f"seen from {m} places; at least {MIN_SIGHTINGS} are needed")
    n = np.column_stack((-np.sin(b), np.cos(b)))
    lam = np.linalg.eigvalsh(n.T @ n)
    spread = math.degrees(math.atan(math.sqrt(max(lam[0], 0.0) / lam[1])))
    if spread < MIN_SPREAD_DEG:
        return failed(f"its sight lines all run one way (spread {spread:.2g} deg < {MIN_SPREAD_DEG:g})", spread)
    w = np.ones(m)
    l = _linear_point(p, n, w)
    if l is None:
        return failed("its sight lines are parallel", spread)
    size = float(np.ptp(p, axis=0).max()) + 1.0
    for _ in range(10):  # IRLS on the lines' perpendicular residuals (metres)
        e = np.einsum("ij,ij->i", n, l[None, :] - p)
        w = _cauchy(e, _mad(e, 1e-12 * size))
        new = _linear_point(p, n, w)
        if new is None:
            break
        done = float(np.abs(new - l).max()) < 1e-12 * size
        l = new
        if done:
            break
    for _ in range(max_iter):  # robust Gauss-Newton on the wrapped angles
        theta, J = _jacobian(l, p)
        r = wrap(b - theta)
        w = _cauchy(r, _mad(r, 1e-12))
        H = J.T @ (w[:, None] * J)
        if not np.linalg.det(H) > 0:
            return failed("its bearings do not fix a point", spread)
        step = np.linalg.solve(H, J.T @ (w * r))
        cost = float(np.sum(w * r**2))
        t = 1.0
        for _half in range(30):
            cand = l + t * step
            rc = wrap(b - _jacobian(cand, p)[0])
            if float(np.sum(w * rc**2)) <= cost:
                break
            t *= 0.5
        l = l + t * step
        if t * float(np.abs(step).max()) < 1e-12 * size:
            break
    theta, J = _jacobian(l, p)
    r = wrap(b - theta)
    scale = _mad(r, 1e-12)
    w = _cauchy(r, scale)
    H = J.T @ (w[:, None] * J)
    dist = float(np.median(np.linalg.norm(l[None, :] - p, axis=1)))
    if not np.all(np.isfinite(l)) or not np.linalg.det(H) > 0:
        return failed("its bearings do not fix a point", spread)
    inliers = int(np.count_nonzero(np.abs(r) <= 3.0 * scale))
    return LandmarkFit(l, H, m, inliers, spread, dist, r, w, None)


@dataclass(frozen=True)
class Triangulation:
    """Every landmark's fit and the noise estimate.

    Attributes (``L`` landmarks):
        landmarks: ``(L, 2)`` metres, NaN where not fitted.
        covariances: ``(L, 2, 2)`` m² (``sigma^2 (J^T W J)^-1``; ``inf`` where not fitted).
        usable: ``(L,)`` well determined (trusted for localization).
        sigma: bearing noise std, radians (at least :data:`SIGMA_FLOOR`).
        fits: the per-landmark :class:`LandmarkFit`.
        why: ``(L,)`` why each unusable landmark is poorly determined (``None`` for usable ones).
    """

    landmarks: NDArray[np.float64]
    covariances: NDArray[np.float64]
    usable: NDArray[np.bool_]
    sigma: float
    fits: tuple[LandmarkFit, ...]
    why: tuple[str | None, ...]


def triangulate_all(X: NDArray[np.float64], positions: NDArray[np.float64]) -> Triangulation:
    """Fit every landmark from world bearings ``X`` ``(m, L)`` (radians, NaN = unseen) at ``positions`` ``(m, 2)``.

    Raises :class:`InvalidInputError` (field ``positions``) when the shapes disagree or a position is not finite.
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim != 2 or P.shape != (X.shape[0], 2):
        raise InvalidInputError(f"positions must be ({X.shape[0]}, 2) metres, got {P.shape}", field="positions")
    if not np.isfinite(P).all():
        raise InvalidInputError("positions must be finite (metres)", field="positions")
    if np.isinf(X).any():
        raise InvalidInputError("bearings must be finite (use NaN for an unseen landmark)", field="bearings")
    fits = tuple(triangulate(P, X[:, j]) for j in range(X.shape[1]))
    fitted = [f for f in fits if f.why is None]
    pooled = np.concatenate([f.residuals for f in fitted]) if fitted else np.zeros(0)
    sigma = robust_sigma(pooled)
    sigma = SIGMA_FLOOR if not sigma >= SIGMA_FLOOR else sigma
    L = X.shape[1]
    landmarks = np.full((L, 2), np.nan)
    cov = np.full((L, 2, 2), np.inf)
    why: list[str | None] = []
    for j, f in enumerate(fits):
        reason = f.why
        if reason is None:
            landmarks[j] = f.position
            cov[j] = sigma**2 * np.linalg.inv(f.information)
            induced = math.sqrt(float(np.linalg.eigvalsh(cov[j])[-1])) / f.median_distance / sigma
            if not induced <= MAX_INDUCED:
                reason = (
                    f"its position is uncertain by {induced:.2g} bearing noise std seen from the survey "
                    f"(at most {MAX_INDUCED:g}): survey it from more places, or wider apart"
                )
        why.append(reason)
    usable = np.array([w is None for w in why], dtype=np.bool_)
    return Triangulation(landmarks, cov, usable, float(sigma), fits, tuple(why))
