"""The "walk metric" geodesic graph: local metrics learned from the robot's own steps.

Why it works.  Bearings are a smooth map ``b(p)`` of the ground position ``p``;
a small ground step ``dp`` changes them by ``db = J dp`` with ``J`` the
``(L, 2)`` Jacobian.  The observations of one robot arrive in time order and
consecutive ones lie one step ``s`` apart in a direction that, pooled over the
passes through a neighbourhood, is about uniform, so the covariance of the
bearing changes around a point is ``C = E[db db^T] = (s^2 / 2) J J^T``.  The
ground length of a bearing difference ``r`` is ``|J^+ r|``, hence, in steps,

    length(r)^2 = r^T (J J^T)^+ r / s^2 = r^T C^+ r / 2,

with ``C^+`` the rank-2 pseudo-inverse (the manifold is 2-D; the other
``L - 2`` directions are normal to it and carry only noise).  No labels are
needed: each vertex gets ``M_v = C_v^+ / 2`` from the steps taken near it, edges
between nearby vertices are measured with the mean of their endpoints'
metrics, and geodesics are shortest paths.

Noise.  At 2 degrees of bearing noise and 0.1 m steps, the noise in a raw step
change is several times the signal, so the bearings of each segment are
smoothed along time (Gaussian, ``smooth`` steps) before differencing; the
smoothed series also become the vertex bearings, which takes the noise out of
the edge lengths.  The smoothing width is chosen from the data: the raw step
changes, projected on the local normal space (pure noise) and tangent plane
(signal + noise), give a noise-to-signal ratio ``q`` and ``smooth = 1.2 q^0.4``
clipped to ``[0.7, 8]`` steps (fitted on the paper preset, see
``bench/graph.py``).

Several streams.  The metric takes every step for one length, but robots do
not all step alike (a survey's random hops inside a cell next to a walk's
0.1 m steps; robots at different speeds).  Pooled unchanged, the longer steps
dominate where they are and the metric is uneven across the room (distances
twice too long in one test).  So each stream's step velocities are first
divided by its step length relative to the other streams' where they meet
(:func:`~service.core.graph_walk_check.relative_step_scales`; 1 for a lone
stream or streams that step alike).

Scale.  Smoothing shortens steps (a turning walk averages to a shorter
displacement), so the metric is first in "smoothed steps";
:mod:`.graph_walk_scale` finds the native length of one raw step from the
autocovariance of the smoothed step velocities, without labels.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

from .angles import wrap, wrapped_residual
from .errors import InvalidInputError
from .graph_parts import (
    GraphParts,
    consecutive_pairs,
    metric_lengths,
    periodic_tree,
    segment_starts,
    tree_query,
    unique_edges,
    wrapped_diff,
)
from .graph_walk_check import relative_step_scales
from .graph_walk_scale import raw_step_length

#: median of a chi-square variable with one degree of freedom (robust variance from squares)
_CHI2_1_MEDIAN = 0.454936

#: smoothing width used for the first pass that estimates the noise-to-signal ratio, steps
_PILOT_SMOOTH = 2.0


def smooth_segments(X: NDArray[np.float64], segments: NDArray[np.int64], width: float) -> NDArray[np.float64]:
    """Gaussian-smooth each segment's bearings along time (``width`` = std in steps); ``(N, L)`` radians.

    Each segment is unwrapped along time first, so a bearing crossing +-pi is
    smoothed as the continuous angle it is.  ``width <= 0`` returns a copy.
    """
    out = X.copy()
    if width <= 0:
        return out
    bounds = np.r_[np.flatnonzero(segment_starts(segments)), len(X)]
    for a, b in itertools.pairwise(bounds.tolist()):
        if b - a > 1:
            out[a:b] = wrap(gaussian_filter1d(np.unwrap(X[a:b], axis=0), width, axis=0, mode="nearest"))
    return out


def step_velocities(S: NDArray[np.float64], segments: NDArray[np.int64]) -> NDArray[np.float64]:
    """Per-row bearing change per step ``(N, L)``: central difference inside a segment, one-sided at its ends.

    Rows of one-row segments get NaN (no step is known there).
    """
    n = len(S)
    starts = segment_starts(segments)
    ends = np.r_[starts[1:], True]
    nxt = np.where(ends, np.arange(n), np.arange(n) + 1)
    prv = np.where(starts, np.arange(n), np.arange(n) - 1)
    span = (nxt - prv).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        vel = wrap(S[np.minimum(nxt, n - 1)] - S[np.maximum(prv, 0)]) / span[:, None]
    vel[span == 0] = np.nan
    return vel


def local_covariances(
    S: NDArray[np.float64], vel: NDArray[np.float64], k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Covariance ``(N, L, L)`` of step velocities over each vertex's ``k`` nearest vertices; eigen-decomposed.

    Returns ``(eigenvalues (N, L) ascending, eigenvectors (N, L, L))``.
    """
    _, nb = tree_query(periodic_tree(S), S, k)
    V = vel[nb]  # (N, k, L)
    ok = ~np.isnan(V[..., 0])
    V = np.where(ok[..., None], V, 0.0)
    count = np.maximum(ok.sum(axis=1), 1)[:, None, None]
    C = np.einsum("nki,nkj->nij", V, V) / count
    lam, U = np.linalg.eigh(C)
    return lam, U


def metric_tensors(lam: NDArray[np.float64], U: NDArray[np.float64], normal_weight: float) -> NDArray[np.float64]:
    """``M = C^+ / 2`` with the rank-2 pseudo-inverse, plus a small penalty on the normal directions.

    The penalty (``normal_weight`` times the smallest tangent precision) keeps
    the attach rule from matching vectors that differ only off the manifold.
    """
    tiny = 1e-18
    lt = np.maximum(lam[:, -2:], tiny)
    Ut = U[:, :, -2:]
    M = np.einsum("nik,nk,njk->nij", Ut, 1.0 / lt, Ut)
    if U.shape[1] > 2 and normal_weight > 0:
        Un = U[:, :, :-2]
        M += normal_weight * np.einsum("nik,n,njk->nij", Un, 1.0 / lt[:, 0], Un)
    return np.asarray(M / 2.0, dtype=np.float64)


def noise_and_signal(
    X: NDArray[np.float64], segments: NDArray[np.int64], U: NDArray[np.float64]
) -> tuple[float, float]:
    """Per-bearing noise variance and per-tangent-direction signal variance of a raw step (rad^2).

    The raw change ``X[t+1] - X[t]`` is written in the eigenbasis ``U[t]`` of
    the local step covariance: its ``L - 2`` normal coordinates are pure noise
    (variance ``2 sigma^2``, estimated robustly from the median square), its two
    tangent coordinates are signal plus the same noise.  Needs ``L >= 3``.
    """
    t = consecutive_pairs(segments)
    coords = np.einsum("nij,ni->nj", U[t], wrapped_diff(X, t))
    normal2 = float(np.median(coords[:, :-2] ** 2)) / _CHI2_1_MEDIAN
    tangent2 = float(np.mean(coords[:, -2:] ** 2)) - normal2
    return normal2 / 2.0, max(tangent2, 1e-12)


def auto_smoothing(noise_var: float, signal_var: float) -> float:
    """Smoothing width (steps) from the noise-to-signal ratio ``q = 2 sigma^2 / signal``: ``1.2 q^0.4`` in [0.7, 8]."""
    q = 2.0 * noise_var / signal_var
    return float(np.clip(1.2 * q**0.4, 0.7, 8.0))


def walk_graph(
    X: NDArray[np.float64],
    segments: NDArray[np.int64],
    *,
    k: int = 10,
    k_cov: int = 40,
    smooth: float | None = None,
    normal_weight: float = 0.1,
) -> GraphParts:
    """Build the walk-metric graph over time-ordered bearings ``X`` ``(N, L)`` radians.

    Args:
        segments: ``(N,)`` stream id per row; consecutive rows of one segment are consecutive steps.
        k: edges kept per vertex (nearest under the local metric; time neighbours are always edges).
        k_cov: vertices pooled to estimate each local step covariance.
        smooth: time-smoothing width in steps; ``None`` picks it from the data.
        normal_weight: penalty on off-manifold directions in the metric (see :func:`metric_tensors`).

    Native unit: smoothed steps; ``steps_per_unit`` converts to raw robot steps.
    """
    n, L = X.shape
    if k < 1 or k_cov < 3:
        raise InvalidInputError("k must be >= 1 and k_cov >= 3", field="k")
    if len(consecutive_pairs(segments)) < 3:
        raise InvalidInputError("the walk metric needs time-ordered segments with at least 3 steps", field="segments")
    k_cov = min(k_cov, n)
    info: dict[str, float] = {}
    noise_var = signal_var = float("nan")
    if smooth is None:
        if L >= 3:
            S0 = smooth_segments(X, segments, _PILOT_SMOOTH)
            _, U0 = local_covariances(S0, step_velocities(S0, segments), k_cov)
            noise_var, signal_var = noise_and_signal(X, segments, U0)
            smooth = auto_smoothing(noise_var, signal_var)
        else:
            smooth = _PILOT_SMOOTH
    S = smooth_segments(X, segments, smooth)
    vel = _even_steps(step_velocities(S, segments), S, segments)
    lam, U = local_covariances(S, vel, k_cov)
    M = metric_tensors(lam, U, normal_weight)
    if L >= 3:
        noise_var, _ = noise_and_signal(X, segments, U)
    else:
        noise_var = float(np.var(wrapped_residual(X, S)))
    c, rho = raw_step_length(vel, M, segments, smooth, noise_var)
    steps_per_unit = 1.0 / c
    edges, weights = _metric_knn_edges(S, M, segments, k)
    info.update(
        smooth=float(smooth), noise_deg=float(np.rad2deg(np.sqrt(noise_var))), steps_per_unit=steps_per_unit, rho=rho
    )
    return GraphParts(S, M, edges, weights, steps_per_unit, info)


def _even_steps(vel: NDArray[np.float64], S: NDArray[np.float64], segments: NDArray[np.int64]) -> NDArray[np.float64]:
    """``vel (N, L)`` (per-row step velocities of the smoothed bearings ``S``) with each stream's steps divided
    by their length relative to the other streams' where they meet; unchanged for a single stream."""
    starts = segment_starts(segments)
    if starts.sum() < 2:
        return vel
    scales = relative_step_scales(S, segments)
    scales = np.where(np.isfinite(scales) & (scales > 0), scales, 1.0)
    stream = np.cumsum(starts) - 1
    return vel / scales[stream][:, None]


def _metric_knn_edges(
    S: NDArray[np.float64], M: NDArray[np.float64], segments: NDArray[np.int64], k: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Each vertex's ``k`` nearest under the local metric (from ``4k`` Euclidean candidates) plus time edges."""
    n = len(S)
    _, cand = tree_query(periodic_tree(S), S, 4 * k + 1)
    R = wrapped_residual(S[cand], S[:, None, :])  # (n, c, L)
    d = metric_lengths(R, 0.5 * (M[:, None] + M[cand]))
    kk = min(k + 1, cand.shape[1])
    order = np.argsort(d, axis=1)[:, :kk]
    rows = np.repeat(np.arange(n, dtype=np.int64), kk)
    cols = np.take_along_axis(cand, order, axis=1).ravel()
    w = np.take_along_axis(d, order, axis=1).ravel()
    t = consecutive_pairs(segments)
    wt = metric_lengths(wrapped_diff(S, t), 0.5 * (M[t] + M[t + 1]))
    return unique_edges(np.r_[rows, t], np.r_[cols, t + 1], np.r_[w, wt])
