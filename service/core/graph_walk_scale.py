"""How long one raw robot step is in the walk metric's native unit, without labels.

The walk metric (:mod:`.graph_walk`) is normalised so a *smoothed* step
velocity has unit length on average.  Smoothing shortens steps (a turning walk
averages out), by a factor that depends on how the heading wanders.  This
module measures it from the data: the lag-``m`` autocovariance of the smoothed
step velocities, measured with the local metrics,

    A(m) = c^2 sum_d acf_a(d) rho^|m + d|  +  sigma^2 E[tr M] acf_f(m),

where ``c`` is the native length of one raw step (what we want), ``rho`` the
step-to-step correlation of the walk's direction (a correlated random walk:
``E[u_t . u_{t+m}] = s^2 rho^m``), ``acf_a`` the autocorrelation of the filter
taking raw steps to smoothed velocities and ``acf_f`` that of the filter taking
bearing noise (variance ``sigma^2`` per bearing) to them.  ``rho`` is found on
a grid, ``c^2`` by least squares for each ``rho``.  Smoothed velocities carry
little noise, so the fit stays stable where a raw-step estimate is swamped by
noise (0.1 m steps at 2 degrees).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .graph_parts import segment_starts

#: gaussian_filter1d's default truncation, in standard deviations
_TRUNCATE = 4.0

#: candidate step-direction correlations
_RHO_GRID = np.linspace(0.0, 0.995, 200)


def gaussian_kernel(width: float) -> NDArray[np.float64]:
    """The normalised kernel ``scipy.ndimage.gaussian_filter1d`` uses for std ``width`` (steps)."""
    if width <= 0:
        return np.ones(1)
    radius = int(_TRUNCATE * width + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / width) ** 2)
    return np.asarray(g / g.sum(), dtype=np.float64)


def _autocorr(h: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Lags ``d`` and ``sum_j h_j h_{j+d}`` of a filter ``h``."""
    ac = np.correlate(h, h, mode="full")
    lags = np.arange(-(len(h) - 1), len(h), dtype=np.int64)
    return lags, np.asarray(ac, dtype=np.float64)


def velocity_autocovariance(
    vel: NDArray[np.float64], M: NDArray[np.float64], segments: NDArray[np.int64], max_lag: int, margin: int
) -> NDArray[np.float64]:
    """``A(m) = mean vel_t^T M_t vel_{t+m}`` for ``m = 0..max_lag``, rows ``margin`` or more from segment ends."""
    n = len(vel)
    starts = np.flatnonzero(segment_starts(segments))
    seg_start = starts[np.searchsorted(starts, np.arange(n), side="right") - 1]
    seg_end = np.r_[starts[1:], n][np.searchsorted(starts, np.arange(n), side="right") - 1]
    t_all = np.arange(n)
    out = np.full(max_lag + 1, np.nan)
    for m in range(max_lag + 1):
        ok = (t_all - seg_start >= margin) & (seg_end - 1 - (t_all + m) >= margin)
        t = t_all[ok]
        if len(t) == 0:
            continue
        a, b = vel[t], vel[t + m]
        good = ~(np.isnan(a).any(axis=1) | np.isnan(b).any(axis=1))
        if np.any(good):
            out[m] = float(np.mean(np.einsum("ni,nij,nj->n", a[good], M[t[good]], b[good])))
    return out


def raw_step_length(
    vel: NDArray[np.float64],
    M: NDArray[np.float64],
    segments: NDArray[np.int64],
    width: float,
    noise_var: float,
) -> tuple[float, float]:
    """``(c, rho)``: native length of one raw step, and the fitted step-direction correlation.

    Args:
        vel: ``(N, L)`` central-difference velocities of the smoothed bearings.
        M: ``(N, L, L)`` native metric tensors.
        width: the Gaussian smoothing std (steps) that produced ``vel``.
        noise_var: per-bearing noise variance (rad^2) of the raw bearings.
    """
    g = gaussian_kernel(width)
    step_filter = np.convolve(g, [0.5, 0.5])
    noise_filter = np.convolve(g, [0.5, 0.0, -0.5])
    lags_a, ac_a = _autocorr(step_filter)
    lags_f, ac_f = _autocorr(noise_filter)
    max_lag = max(4, int(3 * width) + 2)
    margin = len(g) // 2 + 1
    A = velocity_autocovariance(vel, M, segments, max_lag, margin)
    m = np.arange(max_lag + 1)
    good = np.isfinite(A)
    trace = float(np.mean(np.trace(M, axis1=1, axis2=2)))
    noise = np.array([ac_f[lags_f == k].sum() for k in m]) * noise_var * trace
    target = (A - noise)[good]
    best = (np.inf, 1.0, 0.0)
    for rho in _RHO_GRID:
        shape = np.array([np.sum(ac_a * rho ** np.abs(k + lags_a)) for k in m])[good]
        c2 = float(target @ shape / (shape @ shape))
        err = float(np.sum((target - c2 * shape) ** 2))
        if c2 > 0 and err < best[0]:
            best = (err, c2, float(rho))
    _, c2, rho = best
    if not c2 > 0:
        c2 = float(A[0]) if np.isfinite(A[0]) and A[0] > 0 else 1.0
    return float(np.sqrt(c2)), rho
