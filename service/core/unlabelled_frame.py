"""The site's frame for a map learned without labels: the similarity from the map's own frame to the room's.

Unlabelled bearings fix the landmarks and the paths up to a translation and a
positive scale (world frame) or a similarity with rotation (robot frame:
no compass).  The room fixes the rest, in one of three ways:

* **the room's extent** (:func:`fit_to_room`): a walk that stays inside the
  room's walls and roams all of it fills the rectangle ``[0, width] x [0,
  height]``.  The similarity is the maximum-likelihood one for points spread
  evenly over the room, each seen with its own error (covariance ``nu C_i``:
  ``nu`` is fitted too, the blur of the walls tells it), with a small share
  :data:`STRAY` of stray points spread over nine times the room so a few bad
  positions do not widen it.  The scale can be given (from the step length,
  :mod:`service.core.unlabelled_path`); then only the translation (and
  rotation) is fitted.  A rectangle looks the same after a half-turn (and a
  square after a quarter-turn), so a robot-frame map fitted to the room alone
  may come out turned by that much: :attr:`Similarity.ambiguous` says so;
* **the site document's landmark x/y** (:func:`fit_to_points` on the learned
  and the given landmarks): least squares;
* **a few labelled positions** (:func:`fit_to_points` on the fitted positions
  of the labelled rows and their labels): least squares.

:func:`fit_to_points` fits a scale and a translation (and a rotation when
``rotate``), with the scale or the rotation fixed when known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.special import log_ndtr

from .errors import InvalidInputError

#: share of the points the room fit allows to lie anywhere within nine times the room (bad positions)
STRAY = 0.01
#: rows (evenly spaced) the room fit tries each candidate turn on before fitting the best on all
SEARCH_ROWS = 1000
#: the largest |log| of a scale or noise factor the room fit tries
MAX_LOG = 50.0
#: the smallest log-chance a point may get of lying in the room (the stray share takes over long before)
LOG_FLOOR = -700.0


@dataclass(frozen=True)
class Similarity:
    """``room = scale * R(rotation) @ map + translation``.

    Attributes:
        scale: metres per unit of the map's frame (positive).
        rotation: radians (0 for world-frame maps).
        translation: ``(2,)`` metres.
        source: how it was fixed: ``"room"``, ``"landmarks"``, ``"labels"`` (and ``"+step"`` when the step length
            gave the scale).
        noise_factor: the room fit's ``nu`` (NaN for the other sources).
        ambiguous: the fit cannot tell this from its half-turn (or quarter-turn): robot-frame maps fitted to the
            room alone.
    """

    scale: float
    rotation: float
    translation: NDArray[np.float64]
    source: str
    noise_factor: float = math.nan
    ambiguous: bool = False

    def apply(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Points ``(..., 2)`` of the map's frame in the room's, metres."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        p = np.asarray(xy, dtype=np.float64)
        rotated = np.stack((c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]), axis=-1)
        return np.asarray(self.scale * rotated + self.translation)

    def apply_covariance(self, cov: NDArray[np.float64]) -> NDArray[np.float64]:
        """Covariances ``(..., 2, 2)`` of the map's frame in the room's, m²."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        A = self.scale * np.array([[c, -s], [s, c]])
        return np.asarray(A @ np.asarray(cov, dtype=np.float64) @ A.T)


def fit_to_points(
    mine: NDArray[np.float64],
    theirs: NDArray[np.float64],
    *,
    rotate: bool,
    scale: float | None = None,
    source: str,
) -> Similarity:
    """The least-squares similarity taking points ``mine`` ``(n, 2)`` onto ``theirs`` ``(n, 2)`` (rows with a NaN
    in either are left out): scale (or the given ``scale``), translation and, with ``rotate``, rotation.

    Raises :class:`InvalidInputError` (field ``landmarks``) with fewer than 2 distinct pairs (1 with the scale
    given and no rotation).
    """
    ok = np.isfinite(mine).all(axis=1) & np.isfinite(theirs).all(axis=1)
    a, b = np.asarray(mine, dtype=np.float64)[ok], np.asarray(theirs, dtype=np.float64)[ok]
    need = 1 if scale is not None and not rotate else 2
    ca, cb = (a.mean(axis=0), b.mean(axis=0)) if len(a) else (np.zeros(2), np.zeros(2))
    A, B = a - ca, b - cb
    spread = float(np.sum(A**2))
    if len(a) < need or (need == 2 and not spread > 0):
        raise InvalidInputError(
            f"{len(a)} point pairs cannot fix the frame (at least {need} distinct)", field="landmarks"
        )
    rotation = 0.0
    if rotate:
        rotation = math.atan2(float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])), float(np.sum(A * B)))
    c, s = math.cos(rotation), math.sin(rotation)
    Ar = np.column_stack((c * A[:, 0] - s * A[:, 1], s * A[:, 0] + c * A[:, 1]))
    k = scale if scale is not None else float(np.sum(Ar * B)) / spread
    if not k > 0:
        raise InvalidInputError("the points fit only a mirrored or collapsed frame", field="landmarks")
    ra = np.array([c * ca[0] - s * ca[1], s * ca[0] + c * ca[1]])
    return Similarity(k, rotation, cb - k * ra, source)


def _room_loglik(
    theta: NDArray[np.float64],
    Y: NDArray[np.float64],
    C: NDArray[np.float64],
    width: float,
    height: float,
    scale: float | None,
    rotation: float | None,
) -> float:
    """The log-likelihood of the room fit at ``theta`` = ``(tx, ty, log nu[, log scale][, rotation])``."""
    tx, ty, log_nu = theta[0], theta[1], theta[2]
    at = 3
    if max(abs(float(log_nu)), abs(float(theta[at])) if scale is None else 0.0) > MAX_LOG:
        return -math.inf  # a scale or noise factor beyond any room: Nelder-Mead strayed
    k = scale if scale is not None else math.exp(theta[at])
    at += scale is None
    phi = rotation if rotation is not None else float(theta[at])
    c, s = math.cos(phi), math.sin(phi)
    qx = k * (c * Y[:, 0] - s * Y[:, 1]) + tx
    qy = k * (s * Y[:, 0] + c * Y[:, 1]) + ty
    nu = math.exp(log_nu)
    # the errors' spread along the room's axes (rotated covariances)
    vx = c * c * C[:, 0, 0] - 2 * c * s * C[:, 0, 1] + s * s * C[:, 1, 1]
    vy = s * s * C[:, 0, 0] + 2 * c * s * C[:, 0, 1] + c * c * C[:, 1, 1]
    sx, sy = k * np.sqrt(nu * np.maximum(vx, 1e-300)), k * np.sqrt(nu * np.maximum(vy, 1e-300))
    inside = _log_interval(qx, sx, width) + _log_interval(qy, sy, height) - math.log(width * height)
    # strays: evenly over the room grown by its own size on every side (none beyond, so no scale wins by
    # throwing every point out of the room)
    near = (qx > -width) & (qx < 2 * width) & (qy > -height) & (qy < 2 * height)
    stray = np.where(near, -math.log(9.0 * width * height), LOG_FLOOR)
    ll = np.logaddexp(math.log1p(-STRAY) + inside, math.log(STRAY) + stray) + 2.0 * math.log(k)
    return float(np.sum(ll))


def _log_interval(q: NDArray[np.float64], sd: NDArray[np.float64], length: float) -> NDArray[np.float64]:
    """``log(Phi((length - q) / sd) - Phi(-q / sd))``: the chance that a point seen at ``q`` with error ``sd``
    lies in ``[0, length]``, computed on the side of the interval's midpoint where both tails are small (so a
    point far outside still gets a finite log), never below :data:`LOG_FLOOR`."""
    below = q < length / 2  # mirror: the same chance as a point at length - q
    u = np.where(below, length - q, q)
    hi = log_ndtr((length - u) / sd)
    lo = log_ndtr(-u / sd)
    gap = np.minimum(lo - hi, -1e-300)
    return np.asarray(np.maximum(hi + np.log(-np.expm1(gap)), LOG_FLOOR))


def fit_to_room(
    Y: NDArray[np.float64],
    C: NDArray[np.float64],
    width: float,
    height: float,
    *,
    scale: float | None = None,
    rotate: bool = False,
) -> Similarity:
    """The similarity that spreads positions ``Y`` ``(n, 2)`` (map frame, covariances ``C`` ``(n, 2, 2)``) most
    likely evenly over the room ``[0, width] x [0, height]``; see the module docs.  ``scale``: metres per map unit
    when known (then only the translation and rotation are fitted); ``rotate``: fit the rotation too (robot frame).

    Raises :class:`InvalidInputError` (field ``bearings``) with fewer than 10 positioned rows.
    """
    ok = np.isfinite(Y).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
    Y, C = np.asarray(Y, dtype=np.float64)[ok], np.asarray(C, dtype=np.float64)[ok]
    if len(Y) < 10:
        raise InvalidInputError(f"{len(Y)} positioned rows cannot fix the room's frame (at least 10)", field="bearings")
    phis = [0.0]
    if rotate:
        centred = Y - Y.mean(axis=0)
        _, evecs = np.linalg.eigh(centred.T @ centred)
        major = math.atan2(evecs[1, 1], evecs[0, 1])  # the walk's long axis goes along the room's long side
        base = -major + (0.0 if width >= height else math.pi / 2)
        phis = [base + k * math.pi / 2 for k in range(4)]
    fixed_rot = None if rotate else 0.0

    def fit(
        theta0: NDArray[np.float64], Yf: NDArray[np.float64], Cf: NDArray[np.float64]
    ) -> tuple[float, NDArray[np.float64]]:
        def cost(theta: NDArray[np.float64]) -> float:
            value = -_room_loglik(theta, Yf, Cf, width, height, scale, fixed_rot)
            return value if math.isfinite(value) else 1e300

        res = minimize(cost, theta0, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-7, "maxiter": 4000})
        return float(res.fun), np.asarray(res.x, dtype=np.float64)

    # each candidate turn on a subsample first (robot frame: four), then the best on every row
    sub = np.linspace(0, len(Y) - 1, min(SEARCH_ROWS, len(Y))).astype(np.intp)
    candidates = []
    for phi in phis:
        c, s = math.cos(phi), math.sin(phi)
        Yr = np.column_stack((c * Y[:, 0] - s * Y[:, 1], s * Y[:, 0] + c * Y[:, 1]))
        lo, hi = np.quantile(Yr, 0.01, axis=0), np.quantile(Yr, 0.99, axis=0)
        k0 = scale if scale is not None else 0.98 * 0.5 * (width / (hi[0] - lo[0]) + height / (hi[1] - lo[1]))
        t0 = np.array([width / 2, height / 2]) - k0 * (lo + hi) / 2
        theta0 = [t0[0], t0[1], 0.0, *([math.log(k0)] if scale is None else []), *([phi] if rotate else [])]
        candidates.append(fit(np.array(theta0), Y[sub], C[sub]) if len(phis) > 1 else (0.0, np.array(theta0)))
    _, x = fit(min(candidates, key=lambda cand: cand[0])[1], Y, C)
    at = 3
    k = scale if scale is not None else math.exp(x[at])
    at += scale is None
    rotation = float(x[at]) if rotate else 0.0
    return Similarity(k, rotation, np.array(x[:2], dtype=np.float64), "room", math.exp(x[2]), rotate)
