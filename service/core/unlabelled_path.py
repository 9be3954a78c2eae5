"""The metre scale of an unlabelled walk from its known step length, and the walk's smoothed path.

Bundle adjustment gives every row's position up to a scale, each with its own
error (covariance ``C_i`` from its bearings, independent between rows given the
landmarks).  A robot that walks a known step ``s`` (metres) per observation
ties the scale: the fitted path's steps are ``kappa s`` long in the
adjustment's unit.  Measuring ``kappa`` on the fitted steps is biased: noise
lengthens them (0.1 m steps under 0.2 m of position noise) and any smoothing
shortens them.  Instead ``kappa`` is the maximum-likelihood scale of a walk
model that matches a random walk's second-order statistics:

* **the walk**: velocity ``v_i = p_i+1 - p_i``, an AR(1) process
  ``v_i+1 = rho v_i + w_i`` with ``E |v|^2 = (kappa s)^2``.  A correlated random
  walk (fixed step, heading turning by independent random angles) has exactly
  this autocovariance, ``E[v_i . v_i+k] = s^2 rho^k`` with ``rho = E cos(turn)``;
* **the rows**: ``y_i = p_i + e_i``, ``e_i ~ N(0, nu C_i)`` (``nu`` absorbs a
  misjudged noise level).

Given ``(kappa s, rho, nu)`` the model is linear and Gaussian, so a Kalman
filter gives the exact likelihood of every stream's fitted positions; the three
are found by Nelder-Mead on its logarithm, the streams sharing them.  The
likelihood is Gaussian, but only second moments enter the estimate, which is
therefore consistent for a walk of fixed step length too (a wall's bounce
breaks the model a little).  The Rauch-Tung-Striebel smoother then gives each
row's smoothed position and covariance (:func:`fit_walk`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.optimize import minimize

from .errors import InvalidInputError

#: the start's position variance, in units of the noise's (a diffuse first position)
DIFFUSE = 1e6
#: rows whose position variance exceeds this many times the median are left out of the walk model (kept as
#: unobserved steps)
LOOSE = 4.0
#: Nelder-Mead starts of the velocity correlation (the likelihood may have more than one mode in it)
RHO_STARTS = (0.5, 0.9)


@njit(cache=True, nogil=True)
def _predict(x: NDArray[np.float64], P: NDArray[np.float64], rho: float, q: float) -> None:  # pragma: no cover
    """In place: ``x <- F x``, ``P <- F P F^T + Q`` for the state ``(p, v)`` with ``p' = p + v``, ``v' = rho v``."""
    for a in range(2):
        x[a] += x[2 + a]
        x[2 + a] *= rho
    for a in range(2):
        for b in range(2):
            A, B, Bt, D = P[a, b], P[a, 2 + b], P[2 + a, b], P[2 + a, 2 + b]
            P[a, b] = A + B + Bt + D
            P[a, 2 + b] = rho * (B + D)
            P[2 + a, b] = rho * (Bt + D)
            P[2 + a, 2 + b] = rho * rho * D + (q if a == b else 0.0)


@njit(cache=True, nogil=True)
def _kalman(
    Y: NDArray[np.float64],
    R: NDArray[np.float64],
    starts: NDArray[np.int64],
    speed: float,
    rho: float,
    nu: float,
    smooth: bool,
    out_mean: NDArray[np.float64],
    out_cov: NDArray[np.float64],
) -> float:  # pragma: no cover - compiled
    """The log-likelihood of positions ``Y`` ``(n, 2)`` (NaN rows: no observation) with noise ``nu R`` ``(n, 2,
    2)`` under the AR(1)-velocity walk of step ``speed`` and correlation ``rho``, streams starting at ``starts``
    (the first observation of each is the diffuse start and adds nothing); with ``smooth`` also write each row's
    smoothed position ``out_mean`` ``(n, 2)`` and covariance ``out_cov`` ``(n, 2, 2)`` (NaN and ``inf`` for rows
    before a stream's first observation)."""
    n = Y.shape[0]
    q = (1.0 - rho * rho) * speed * speed / 2.0
    keep = n if smooth else 0
    xf, Pf = np.zeros((keep, 4)), np.zeros((keep, 4, 4))
    xp, Pp = np.zeros((keep, 4)), np.zeros((keep, 4, 4))
    x, P = np.zeros(4), np.zeros((4, 4))
    K = np.zeros((4, 2))
    HP = np.zeros((2, 4))
    ll = 0.0
    log_two_pi = math.log(2.0 * math.pi)
    for s in range(starts.shape[0]):
        a = starts[s]
        b = starts[s + 1] if s + 1 < starts.shape[0] else n
        x[:] = 0.0
        P[:, :] = 0.0
        started = False
        first = b  # the stream's first observed row (rows before it have no estimate)
        for i in range(a, b):
            if started:
                _predict(x, P, rho, q)
            if smooth:
                xp[i] = x
                Pp[i] = P
            if not math.isnan(Y[i, 0]):
                if not started:  # diffuse start: the first observation fixes the position
                    x[0], x[1] = Y[i, 0], Y[i, 1]
                    big = DIFFUSE * nu * (R[i, 0, 0] + R[i, 1, 1])
                    P[0, 0] = P[1, 1] = big
                    P[2, 2] = P[3, 3] = speed * speed / 2.0
                    first = i
                    if smooth:
                        xp[i] = x
                        Pp[i] = P
                s00, s01 = P[0, 0] + nu * R[i, 0, 0], P[0, 1] + nu * R[i, 0, 1]
                s10, s11 = P[1, 0] + nu * R[i, 1, 0], P[1, 1] + nu * R[i, 1, 1]
                det = s00 * s11 - s01 * s10
                if not det > 0.0:
                    return -math.inf
                i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
                r0, r1 = Y[i, 0] - x[0], Y[i, 1] - x[1]
                if started:
                    m2 = r0 * (i00 * r0 + i01 * r1) + r1 * (i10 * r0 + i11 * r1)
                    ll -= 0.5 * (m2 + math.log(det) + 2.0 * log_two_pi)
                for u in range(4):
                    K[u, 0] = P[u, 0] * i00 + P[u, 1] * i10
                    K[u, 1] = P[u, 0] * i01 + P[u, 1] * i11
                for u in range(4):
                    HP[0, u], HP[1, u] = P[0, u], P[1, u]
                for u in range(4):
                    x[u] += K[u, 0] * r0 + K[u, 1] * r1
                    for v in range(4):
                        P[u, v] -= K[u, 0] * HP[0, v] + K[u, 1] * HP[1, v]
                for u in range(4):
                    for v in range(u + 1, 4):
                        m = 0.5 * (P[u, v] + P[v, u])
                        P[u, v] = P[v, u] = m
                started = True
            if smooth:
                xf[i] = x
                Pf[i] = P
        if smooth:
            for i in range(a, first):
                out_mean[i, 0] = out_mean[i, 1] = math.nan
                out_cov[i, :, :] = math.inf
        if smooth and first < b:
            xs = xf[b - 1].copy()
            Ps = Pf[b - 1].copy()
            out_mean[b - 1] = xs[:2]
            out_cov[b - 1] = Ps[:2, :2]
            F = np.eye(4)
            F[0, 2] = F[1, 3] = 1.0
            F[2, 2] = F[3, 3] = rho
            jitter = 1e-12 * np.eye(4)
            for i in range(b - 2, first - 1, -1):
                G = Pf[i] @ F.T @ np.linalg.inv(Pp[i + 1] + jitter * (Pp[i + 1, 0, 0] + Pp[i + 1, 2, 2]))
                xs = xf[i] + G @ (xs - xp[i + 1])
                Ps = Pf[i] + G @ (Ps - Pp[i + 1]) @ G.T
                out_mean[i] = xs[:2]
                out_cov[i] = 0.5 * (Ps[:2, :2] + Ps[:2, :2].T)
    return ll


@dataclass(frozen=True)
class WalkFit:
    """The walk model fitted to ordered streams.

    Attributes:
        step: the walk's step in the positions' unit (``kappa s``).
        rho: the step-to-step correlation of the walk's velocity.
        noise_factor: ``nu``, the rows' noise over their stated covariance.
        positions: ``(n, 2)`` the smoothed positions (same unit, rows in the streams' order).
        covariances: ``(n, 2, 2)`` their covariances.
        log_likelihood: at the fit.
    """

    step: float
    rho: float
    noise_factor: float
    positions: NDArray[np.float64]
    covariances: NDArray[np.float64]
    log_likelihood: float


def _starts(segment: NDArray[np.int64]) -> NDArray[np.int64]:
    return np.flatnonzero(np.r_[True, segment[1:] != segment[:-1]]).astype(np.int64)


def fit_walk(Y: NDArray[np.float64], R: NDArray[np.float64], segment: NDArray[np.int64]) -> WalkFit:
    """Fit the walk model of the module docs to positions ``Y`` ``(n, 2)`` (NaN rows: not observed) with
    covariances ``R`` ``(n, 2, 2)``, in time order within each stream ``segment`` ``(n,)`` (consecutive equal
    values); returns the fit with the smoothed path.

    Raises :class:`InvalidInputError` (field ``bearings``) with fewer than 3 observed rows.
    """
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    R = np.ascontiguousarray(np.where(np.isfinite(R), R, 0.0), dtype=np.float64)
    ok = np.isfinite(Y).all(axis=1) & (np.linalg.det(R) > 0)
    spread = np.trace(R, axis1=1, axis2=2)
    if ok.any():  # rows the bearings barely fix have heavy-tailed errors a Gaussian model mistakes for motion
        ok &= spread <= LOOSE * float(np.median(spread[ok]))
    if int(ok.sum()) < 3:
        raise InvalidInputError("a walk needs at least 3 positioned rows to fix its step", field="bearings")
    Y = np.where(ok[:, None], Y, np.nan)
    starts = _starts(np.asarray(segment, dtype=np.int64))
    mean, cov = np.zeros((Y.shape[0], 2)), np.zeros((Y.shape[0], 2, 2))
    d = np.diff(Y, axis=0)
    same = np.asarray(segment)[1:] == np.asarray(segment)[:-1]
    raw = np.hypot(d[:, 0], d[:, 1])[same & np.isfinite(d).all(axis=1)]
    noise = float(np.median(np.sqrt(R[ok, 0, 0] + R[ok, 1, 1])))
    speed0 = max(float(np.median(raw)) / 3.0 if raw.size else noise, 1e-6 * max(noise, 1e-12))

    def cost(theta: NDArray[np.float64]) -> float:
        speed, rho, nu = math.exp(theta[0]), math.tanh(theta[1]), math.exp(theta[2])
        ll = _kalman(Y, R, starts, speed, rho, nu, False, mean, cov)
        return -ll if math.isfinite(ll) else 1e300

    best = None
    for rho0 in RHO_STARTS:
        res = minimize(
            cost,
            np.array([math.log(speed0), math.atanh(rho0), 0.0]),
            method="Nelder-Mead",
            options={"xatol": 1e-5, "fatol": 1e-6, "maxiter": 2000},
        )
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    speed, rho, nu = math.exp(best.x[0]), math.tanh(best.x[1]), math.exp(best.x[2])
    ll = _kalman(Y, R, starts, speed, rho, nu, True, mean, cov)
    return WalkFit(speed, rho, nu, mean, cov, ll)
