"""Running accuracy of the estimates a robot gets back, judged against its own ground truth.

The robot remembers the true position and cell of each observation it sent,
keyed by the observation's time stamp ``t`` (the service echoes ``t`` in the
estimate), and scores each estimate when it arrives: a hit when the estimated
cell is the true cell, and the distance between the estimated and the true
position.  Estimates with no remembered truth (too old, or another robot's)
are ignored.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass

from service import wire


@dataclass(frozen=True)
class Truth:
    """Where the robot really was when it took one observation."""

    x: float
    y: float
    cell: int


@dataclass(frozen=True)
class AccuracyReport:
    """A snapshot of a robot's running scores.

    Attributes:
        sent: observations published.
        estimates: estimates received and matched to a sent observation.
        hits: estimates whose cell was the true cell.
        accuracy: ``hits / estimates`` (NaN before the first estimate).
        recent_accuracy: share of hits among the newest ``window`` estimates
            (NaN before the first): shows the model getting better while it learns.
        mean_error_m: mean distance between estimated and true position, metres, over the
            estimates that carry a position (NaN before any).
        unknown: estimates flagged ``unknown`` (fits no cell).
        model_version: model version of the latest estimate (``None`` before any).
    """

    sent: int
    estimates: int
    hits: int
    accuracy: float
    recent_accuracy: float
    mean_error_m: float
    unknown: int
    model_version: int | None


class AccuracyTracker:
    """Matches estimates to remembered truths and keeps running totals.

    Args:
        capacity: truths remembered at most (the oldest are forgotten first),
            so a robot whose estimates never come back uses bounded memory.
        window: estimates the recent accuracy is measured over.
    """

    def __init__(self, capacity: int = 10_000, window: int = 100) -> None:
        self._capacity = capacity
        self._recent: deque[bool] = deque(maxlen=window)
        self._pending: OrderedDict[float, Truth] = OrderedDict()
        self.sent = 0
        self.estimates = 0
        self.hits = 0
        self.unknown = 0
        self._error_sum = 0.0
        self._positioned = 0
        self.model_version: int | None = None

    def sent_observation(self, t: float, truth: Truth) -> None:
        """Remember the truth of the observation stamped ``t``."""
        self.sent += 1
        self._pending[t] = truth
        while len(self._pending) > self._capacity:
            self._pending.popitem(last=False)

    def received(self, estimate: wire.Estimate) -> bool:
        """Score ``estimate``; returns whether it matched a remembered observation."""
        truth = self._pending.pop(estimate.t, None) if estimate.t is not None else None
        if truth is None:
            return False
        self.estimates += 1
        hit = estimate.cell == truth.cell  # a neuron-only estimate (cell None) is a miss
        self.hits += int(hit)
        self._recent.append(hit)
        self.unknown += int(estimate.unknown)
        if estimate.position is not None:
            self._positioned += 1
            self._error_sum += math.hypot(estimate.position.x - truth.x, estimate.position.y - truth.y)
        self.model_version = estimate.model_version
        return True

    def report(self) -> AccuracyReport:
        """The running scores now."""
        n = self.estimates
        return AccuracyReport(
            sent=self.sent,
            estimates=n,
            hits=self.hits,
            accuracy=self.hits / n if n else math.nan,
            recent_accuracy=sum(self._recent) / len(self._recent) if self._recent else math.nan,
            mean_error_m=self._error_sum / self._positioned if self._positioned else math.nan,
            unknown=self.unknown,
            model_version=self.model_version,
        )
