"""Is a stream of bearing vectors a walk?  The test the geodesic graph asks of its training data first.

The walk metric (:mod:`.graph_walk`) learns its local metrics from the
bearing changes between *consecutive* observations of a stream, so it is only
right when consecutive observations are near neighbours on the ground: one
robot's time-ordered walk.  Fed anything else it builds a graph without error
and answers distances that are wrong (a survey posted in random order gave
distances 1.7 times too long).  This module tells the two apart before the
graph is built.

The statistic.  For one stream of ``n`` complete bearing vectors ``X (n, L)``
(radians), with ``d(u, v)`` the wrapped Euclidean distance in bearing space:

* ``step``: the median of ``d(x_t, x_{t+1})`` over consecutive rows;
* ``spread``: the median of ``d(x_i, x_j)`` over pairs of rows that are *not*
  consecutive (all of them for a short stream, else :data:`N_PAIRS` pairs drawn
  by a fixed seed, so the verdict is reproducible);
* ``ratio = step / spread``;
* ``lag_ratio``: the median distance at lag 1 over the smallest median distance
  at lags 2..:data:`MAX_LAG` (``d(x_t, x_{t+m})``).

In a walk consecutive rows are one step apart while two rows taken at random
are anywhere in the walked area, so ``ratio`` is well below 1 (about the step
over the size of the area, noise included).  When the order carries no
information -- a survey in random order, a robot standing still (its rows
differ by noise only) -- a consecutive pair *is* a random pair, and ``ratio``
is 1 up to sampling noise, whatever the room, the noise or ``n``.  ``k``
robots interleaved under one id (no ``t`` to order them, or the same ``t``
clock) may roam close together, so their ``ratio`` can be as low as 0.6; but
then the rows ``k`` apart are one robot's consecutive steps, much nearer than
the rows 1 apart, and ``lag_ratio`` is far above 1 (a walk's distances grow
with the lag, noise holds them level: ``lag_ratio <= 1`` up to sampling
noise).  A stream is a walk when ``ratio <=`` :data:`MAX_STEP_RATIO` and
``lag_ratio <=`` :data:`MAX_LAG_RATIO`.  A stream of fewer than
:data:`MIN_JUDGED_ROWS` rows cannot be told from noise that way: it is
``"short"`` and the graph leaves it out too.

Calibration (``bench/walk_check.py``: the paper room and a 6 x 4 m room of
8 x 12 cells with five landmarks, noise 0-2 degrees, steps 0.05-0.5 m, turn std
0.2-1 rad, streams of 50-2000 rows, 4 seeds).  At 100+ rows, ``ratio``: walks
at most 0.65, surveys posted cell after cell at most 0.41; shuffled surveys at
least 0.88, still and vibrating robots at least 0.90.  ``lag_ratio``: walks at
most 1.11, cell-by-cell surveys at most 1.29; interleaved robots at least 2.24
(1.43 under 100 rows).  Of the 50-row walks, 3 of the 24 with 0.05 m steps at
2 degrees (walks that move less than their noise) fail: left out, not wrong.
See docs/science.md.

Which of the failures it is.  A stream that does not move is named so: when
its rows are identical (``spread`` 0), when most consecutive steps are zero
(``still_share`` > 1/2: a noiseless robot that mostly stands), or when its
variance is not confined to a plane.  Positions on the ground map to a 2-D
surface in bearing space, so a stream that goes places has most of its variance
in two principal directions (84 % or more in the calibration: the surface
bends); a still robot's rows differ by sensor noise alone, which is the same in
every one of the ``L`` directions, so its top two hold about ``2 / L`` of it
(76 % at most in the calibration; ``planar`` < :data:`MIN_PLANAR`, judged for
``L >= 3`` only).

Streams that step differently.  The walk metric also takes every stream's
step for the same length; :func:`relative_step_scales` compares the streams'
step lengths where they meet; the walk metric divides each stream's steps by
its scale (:mod:`.graph_walk`), and training says when they differ by more
than :data:`MAX_STEP_SCALE_SPREAD` (a survey's random hops next to a walk's
0.1 m steps: about 25 times; two walks of 0.1 and 0.3 m steps: 3.6).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .angles import wrap
from .graph_parts import periodic_tree, tree_query

#: a stream is a walk when its median consecutive step is at most this share of its median pair distance
MAX_STEP_RATIO = 0.75

#: ... and its lag-1 median distance at most this multiple of the smallest at lags 2..MAX_LAG
MAX_LAG_RATIO = 1.35

#: the largest lag compared (catches up to this many robots interleaved under one id)
MAX_LAG = 8

#: streams with fewer rows are too short to judge ("short": left out of the graph)
MIN_JUDGED_ROWS = 50

#: a moving stream holds at least this share of its bearing variance in its top two principal directions
MIN_PLANAR = 0.8

#: a consecutive step shorter than this (radians) is "no move at all"
ZERO_STEP_RAD = 1e-9

#: more than this share of zero steps: the stream does not move
MAX_STILL_SHARE = 0.5

#: streams whose relative step scales (:func:`relative_step_scales`) differ by more than this factor are named
MAX_STEP_SCALE_SPREAD = 4.0

#: pairs of non-consecutive rows the spread is measured over (all of them when fewer exist)
N_PAIRS = 4096

#: seed of the pair sample (the verdict is a function of the data alone)
PAIR_SEED = 0

Verdict = Literal["walk", "unordered", "interleaved", "still", "short"]


@dataclass(frozen=True)
class StreamCheck:
    """The walk test of one stream (see the module docstring).

    Attributes:
        n: rows in the stream.
        step: median bearing-space distance between consecutive rows, radians.
        spread: median bearing-space distance between non-consecutive rows, radians.
        ratio: ``step / spread`` (``nan`` when ``spread`` is 0).
        lag_ratio: median lag-1 distance over the smallest median distance at lags 2..:data:`MAX_LAG`
            (``nan`` when that is 0 or the stream is too short for lag 2).
        still_share: share of consecutive steps shorter than :data:`ZERO_STEP_RAD`.
        planar: share of the stream's bearing variance in its top two principal directions (1 for ``L <= 2``).
        verdict: ``"walk"``, ``"unordered"`` (consecutive rows are no nearer than any two), ``"interleaved"``
            (rows a few apart are nearer than consecutive ones), ``"still"`` or ``"short"``.
    """

    n: int
    step: float
    spread: float
    ratio: float
    lag_ratio: float
    still_share: float
    planar: float
    verdict: Verdict

    @property
    def is_walk(self) -> bool:
        """Whether the geodesic graph may learn from this stream."""
        return self.verdict == "walk"

    def reason(self) -> str:
        """Why the stream is not a walk, in words with its numbers (empty for a walk)."""
        if self.verdict == "walk":
            return ""
        if self.verdict == "short":
            return f"{self.n} rows are too few to tell a walk from noise (the walk test needs {MIN_JUDGED_ROWS})"
        if self.verdict == "interleaved":
            return (
                f"rows a few apart are nearer than consecutive ones (lag-1 distance {self.lag_ratio:.2f} times the "
                f"smallest at lags 2-{MAX_LAG}; a walk's is at most {MAX_LAG_RATIO}): several robots interleaved "
                "under one id"
            )
        if self.verdict == "still":
            return (
                f"it does not move (its {self.n} rows differ by noise only: median step {self.step:.3g} rad, "
                f"spread {self.spread:.3g} rad, {100 * self.still_share:.0f}% zero steps, "
                f"{100 * self.planar:.0f}% of its variance in a plane)"
            )
        return (
            f"its consecutive observations are not near neighbours (median step {self.ratio:.2f} of the median "
            f"distance between any two of its {self.n} rows; a walk's is at most {MAX_STEP_RATIO}): "
            "a survey in no walking order"
        )


def _distances(X: NDArray[np.float64], i: NDArray[np.int64], j: NDArray[np.int64]) -> NDArray[np.float64]:
    """Wrapped Euclidean distances ``(len(i),)`` between rows ``X[i]`` and ``X[j]``, radians."""
    return np.asarray(np.linalg.norm(wrap(X[j] - X[i]), axis=1), dtype=np.float64)


def _pairs(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Row pairs ``i < j`` with ``j - i >= 2``: every one when there are at most :data:`N_PAIRS`, else a seeded
    sample of :data:`N_PAIRS` (with replacement)."""
    total = (n - 1) * (n - 2) // 2
    if total <= N_PAIRS:
        i, j = np.triu_indices(n, k=2)
        return i.astype(np.int64), j.astype(np.int64)
    rng = np.random.default_rng(PAIR_SEED)
    a = rng.integers(0, n, size=4 * N_PAIRS)
    b = rng.integers(0, n, size=4 * N_PAIRS)
    keep = np.abs(a - b) >= 2
    a, b = a[keep][:N_PAIRS], b[keep][:N_PAIRS]
    return np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)


def _planar_share(X: NDArray[np.float64]) -> float:
    """Share of the variance of ``X (n, L)`` (unwrapped around its first row) in its top two principal axes."""
    if X.shape[1] <= 2:
        return 1.0
    R = wrap(X - X[0])
    lam = np.linalg.eigvalsh(np.cov(R, rowvar=False))
    total = float(lam.sum())
    return float(lam[-2:].sum() / total) if total > 0 else 0.0


def _lag_ratio(X: NDArray[np.float64], step: float) -> float:
    """Median lag-1 distance ``step`` over the smallest median distance at lags 2..:data:`MAX_LAG` of ``X``."""
    n = len(X)
    lags = [m for m in range(2, MAX_LAG + 1) if m < n]
    if not lags:
        return float("nan")
    nearest = min(float(np.median(np.linalg.norm(wrap(X[m:] - X[:-m]), axis=1))) for m in lags)
    return step / nearest if nearest > 0 else float("nan")


def check_stream(X: NDArray[np.float64]) -> StreamCheck:
    """The walk test of one time-ordered stream ``X (n, L)`` of complete bearing vectors, radians, ``n >= 3``."""
    X = np.asarray(X, dtype=np.float64)
    n = int(X.shape[0])
    if n < 3:
        raise ValueError(f"the walk test needs at least 3 rows, got {n}")
    t = np.arange(n - 1, dtype=np.int64)
    steps = _distances(X, t, t + 1)
    pi, pj = _pairs(n)
    spread = float(np.median(_distances(X, pi, pj)))
    step = float(np.median(steps))
    still_share = float(np.mean(steps < ZERO_STEP_RAD))
    ratio = step / spread if spread > 0 else float("nan")
    lag_ratio = _lag_ratio(X, step)
    planar = _planar_share(X)
    verdict: Verdict
    if spread <= ZERO_STEP_RAD or still_share > MAX_STILL_SHARE:
        verdict = "still"
    elif n < MIN_JUDGED_ROWS:
        verdict = "short"
    elif lag_ratio > MAX_LAG_RATIO:
        verdict = "interleaved"
    elif ratio <= MAX_STEP_RATIO:
        verdict = "walk"
    else:
        verdict = "still" if planar < MIN_PLANAR else "unordered"
    return StreamCheck(n, step, spread, ratio, lag_ratio, still_share, planar, verdict)


def check_streams(X: NDArray[np.float64], segments: NDArray[np.int64]) -> list[StreamCheck]:
    """:func:`check_stream` of every segment of ``X (N, L)`` (rows grouped by ``segments (N,)``, in time order
    within each), in order of first appearance; a segment needs at least 3 rows."""
    starts = np.flatnonzero(np.r_[True, segments[1:] != segments[:-1]])
    bounds = np.r_[starts, len(segments)]
    return [check_stream(X[a:b]) for a, b in itertools.pairwise(bounds.tolist())]


def relative_step_scales(X: NDArray[np.float64], segments: NDArray[np.int64], k: int = 10) -> NDArray[np.float64]:
    """How long each stream's steps are next to the other streams' where they meet; ``(n_streams,)``.

    The walk metric takes every consecutive step for one step of the same
    length, whoever took it; streams whose steps differ in length (a survey's
    random hops and a walk's 0.1 m steps, robots at different speeds) make its
    metric uneven, and distances come out wrong (twice too long in one test).
    For each step ``x_t -> x_{t+1}`` of a stream (``X (N, L)`` radians, rows
    grouped by ``segments (N,)`` in time order) the reference is the median
    length of the forward steps of the ``k`` nearest rows of the *other*
    streams; a stream's scale is the median of its step lengths over their
    references: 1 when the streams step alike, about ``s_a / s_b`` between two
    streams of step ``s_a`` and ``s_b``.  NaN for a stream with no other stream
    to compare with (so ``[nan]`` for one stream).
    """
    starts = np.flatnonzero(np.r_[True, segments[1:] != segments[:-1]])
    stream = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(segments)]))
    has_next = np.r_[segments[1:] == segments[:-1], False]
    length = np.full(len(X), np.nan)
    t = np.flatnonzero(has_next)
    length[t] = _distances(X, t, t + 1)
    out = np.full(len(starts), np.nan)
    for s in range(len(starts)):
        mine = np.flatnonzero((stream == s) & has_next)
        others = np.flatnonzero((stream != s) & has_next)
        if mine.size == 0 or others.size == 0:
            continue
        _, nb = tree_query(periodic_tree(X[others]), X[mine], k)
        reference = np.median(length[others][nb], axis=1)
        ok = reference > 0
        if ok.any():
            out[s] = float(np.median(length[mine][ok] / reference[ok]))
    return out
