"""Angle arithmetic on bearings (radians).

Bearings live on the circle, not the line: two bearings of ``+3.1`` and
``-3.1`` rad are 0.08 rad apart, not 6.2.  Every comparison of bearings in
bearloc goes through :func:`wrapped_residual`, and every average through
:func:`circular_mean`, so a cell whose bearings straddle +-pi is handled right.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * np.pi


def wrap(angles: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (radians, any shape) into ``[-pi, pi)``. NaN stays NaN."""
    a = np.asarray(angles, dtype=np.float64)
    return np.mod(a + np.pi, TWO_PI) - np.pi


def wrapped_residual(x: ArrayLike, mu: ArrayLike) -> NDArray[np.float64]:
    """Signed angular difference ``x - mu`` wrapped into ``[-pi, pi)``.

    Broadcasts like ``x - mu``; NaN in either operand gives NaN.
    """
    return wrap(np.asarray(x, dtype=np.float64) - np.asarray(mu, dtype=np.float64))


def circular_mean(
    angles: ArrayLike,
    axis: int | None = 0,
    weights: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Mean direction of ``angles`` along ``axis``: ``atan2(mean sin, mean cos)``.

    NaN entries (an unseen landmark) are ignored; an all-NaN slice gives NaN.
    ``weights`` (broadcastable to ``angles``) weight each entry, e.g. counts.
    The result is in ``[-pi, pi)``.
    """
    a = np.asarray(angles, dtype=np.float64)
    w = np.ones_like(a) if weights is None else np.broadcast_to(np.asarray(weights, dtype=np.float64), a.shape)
    seen = ~np.isnan(a)
    w = np.where(seen, w, 0.0)
    s = np.sum(w * np.sin(np.where(seen, a, 0.0)), axis=axis)
    c = np.sum(w * np.cos(np.where(seen, a, 0.0)), axis=axis)
    total = np.sum(w, axis=axis)
    out = wrap(np.arctan2(s, c))
    return np.where(total > 0, out, np.nan)


def unwrap_around(x: ArrayLike, centre: ArrayLike) -> NDArray[np.float64]:
    """Represent angles ``x`` on the real line next to ``centre``: ``centre + wrap(x - centre)``.

    Useful to put a cloud of bearings into one chart before linear statistics
    (variance, covariance) are computed around its circular mean.
    """
    c = np.asarray(centre, dtype=np.float64)
    return c + wrapped_residual(x, c)
