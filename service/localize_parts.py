"""The Estimate's fields as plain values, and the answers of the parts beside the world-frame cells: the
geometric measure's and the SOM part's alone, and the covariance of a cell posterior's centres.

Part of the one localize path (:mod:`service.localize`, whose :class:`~service.localize.Localizer` calls these
and whose serialiser writes their bytes).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, TypedDict

import numpy as np
from numpy.typing import NDArray

from service import wire
from service.core import geometric_kernel as gk
from service.core.bearing_frames import to_world
from service.core.errors import NotReadyError
from service.core.geometric import REASONS
from service.snapshot import Snapshot


class PositionFields(TypedDict):
    """A :class:`wire.Position` as plain values: metres in the room frame."""

    x: float
    y: float


class EstimateFields(TypedDict):
    """The fields of a :class:`wire.Estimate` as plain values, in the model's field order (see its docs)."""

    cell: int | None
    probabilities: list[float] | None
    position: PositionFields | None
    unknown: bool
    metric: str
    model_version: int
    robot_id: str | None
    t: float | None
    neuron: int | None
    neuron_probabilities: list[float] | None
    position_covariance: list[list[float]] | None
    heading: float | None
    heading_std: float | None
    unknown_reason: str | None


class BearingQuery(Protocol):
    """What the localizer reads of a query: a :class:`wire.LocalizeQuery` or a :class:`wire.Observation`
    (whose ``metric`` is always ``"auto"`` and whose robot time ``t`` goes into its estimate)."""

    @property
    def bearings(self) -> wire.Bearings: ...

    @property
    def unit(self) -> str: ...

    @property
    def metric(self) -> str: ...

    @property
    def robot_id(self) -> str | None: ...

    @property
    def t(self) -> float | None: ...

    @property
    def frame(self) -> str: ...


#: why a cell measure's answer is unknown
UNKNOWN_CELLS = "the bearings fit no cell well (chi-square test on the best cell)"


def raw_to_radians(raw: NDArray[np.float64], deg: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Bearings as sent ``(m, L)`` (NaN = unseen; row ``i`` in degrees where ``deg[i]``) in radians wrapped to
    ``[-pi, pi)``, bit for bit :func:`wire.to_radians` of each row."""
    a = raw.copy()
    if deg.any():
        a[deg] = np.deg2rad(a[deg])
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


class Centres:
    """A snapshot's cell centres ``(K, 2)`` (C-ordered, metres), extended with the weights of their second moments.

    A cell locator called with :attr:`extended` ``(K, 5)`` (columns ``x, y, dx^2, dx dy, dy^2``, each centre's
    offset ``dx, dy`` from the room's middle) writes in the same compiled call the posterior-weighted position
    and the second moments about the middle, from which :func:`covariance_fields` makes the 2 x 2 covariance of
    the posterior's centres with three products.  Moments about the room's middle lose little to rounding in
    the difference.  :meth:`moments` does the same for a posterior computed elsewhere (the SOM part's).
    """

    __slots__ = ("_weights", "centres", "extended", "middle")

    def __init__(self, snapshot: Snapshot) -> None:
        w = snapshot.world
        self.centres = np.ascontiguousarray(snapshot.centres)
        self.middle = (w.width / 2.0, w.height / 2.0)
        d = self.centres - np.array(self.middle)
        second = np.column_stack([d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2])
        self.extended = np.ascontiguousarray(np.column_stack([self.centres, second]))
        self._weights = np.column_stack([second, d])

    def moments(self, P: NDArray[np.float64]) -> list[list[float]]:
        """Per row of the posteriors ``P`` ``(m, K)`` the moments ``[E dx^2, E dx dy, E dy^2, E dx, E dy]`` of the
        cell centres' offsets from the room's middle (m^2, m)."""
        return (P @ self._weights).tolist()


def covariance_fields(sxx: float, sxy: float, syy: float, dx: float, dy: float) -> list[list[float]]:
    """``[[sxx, sxy], [sxy, syy]]`` (m^2) from the second moments ``E dx^2, E dx dy, E dy^2`` about a point and the
    mean offset ``dx, dy`` from it (variances never below 0)."""
    cxy = sxy - dx * dy
    return [[max(sxx - dx * dx, 0.0), cxy], [cxy, max(syy - dy * dy, 0.0)]]


def neuron_columns(
    snapshot: Snapshot, raw: NDArray[np.float64], deg: NDArray[np.bool_], metric: str, level: float
) -> tuple[NDArray[np.float64], list[int], list[bool]]:
    """The SOM part's columns of each row of bearings ``raw`` ``(m, L)`` as sent (rows in degrees where ``deg``):
    the neuron probabilities ``(m, K)`` under ``metric``, the 1-based best neuron and the unknown test on the
    neurons, from one compiled call of the neuron classifier's locator (:meth:`CellClassifier.locator`)."""
    som = snapshot.som
    assert som is not None
    classifier = som.classifier
    K = classifier.n_cells
    out = classifier.locator(metric, level)(raw, deg, np.empty((K, 0)))
    return out[:, :K], (out[:, K] + 1.0).astype(np.int64).tolist(), (out[:, K + 1] > 0.0).tolist()


def geometric_fields(
    snapshot: Snapshot,
    queries: Sequence[BearingQuery],
    idx: list[int],
    raw: NDArray[np.float64],
    deg: NDArray[np.bool_],
    robot: bool,
    level: float,
) -> list[EstimateFields]:
    """The geometric estimates of ``queries[i]`` for ``i`` in ``idx`` (bearings ``raw`` as sent, rows in degrees
    where ``deg``) in the world or the ``robot`` frame: one call of the model's compiled locator.  NotReadyError
    (field ``metric``) when ``snapshot`` has no geometric part."""
    model = snapshot.geometric
    if model is None:
        raise NotReadyError(
            "this model has no geometric part: train from labelled observations with positions "
            "(robot-frame ones with their heading)",
            field="metric",
        )
    K, version = snapshot.world.n_cells, snapshot.version
    located = model.locator(level)(raw, deg, robot)
    P: Sequence[list[float] | None] | None = None
    best: Sequence[int | None] | None = None
    if snapshot.som is not None:  # the neurons' Mahalanobis measure
        if robot:
            P, best = _robot_neurons(snapshot, raw, deg, located[:, K + gk.HEADING], level)
        else:
            neurons, best, _ = neuron_columns(snapshot, raw, deg, "mahalanobis", level)
            P = neurons.tolist()
    out: list[EstimateFields] = []
    for k, (i, row) in enumerate(zip(idx, located.tolist(), strict=True)):
        q = queries[i]
        e = row[K:]
        x, y, sxx, sxy, syy = e[gk.X], e[gk.Y], e[gk.SXX], e[gk.SXY], e[gk.SYY]
        cell = int(e[gk.CELL]) + 1
        fixed = abs(sxx) < np.inf and abs(syy) < np.inf and abs(sxy) < np.inf
        heading, heading_var = e[gk.HEADING], e[gk.HEADING_VAR]
        out.append(
            {
                "cell": cell if cell > 0 else None,
                "probabilities": row[:K],
                "position": {"x": x, "y": y} if fixed and x == x and y == y else None,
                "unknown": e[gk.UNKNOWN] > 0.5,
                "metric": wire.GEOMETRIC,
                "model_version": version,
                "robot_id": q.robot_id,
                "t": q.t,
                "neuron": None if best is None else best[k],
                "neuron_probabilities": None if P is None else P[k],
                "position_covariance": [[sxx, sxy], [sxy, syy]] if fixed else None,
                "heading": heading if heading == heading else None,
                "heading_std": heading_var**0.5 if heading_var == heading_var and heading_var < np.inf else None,
                "unknown_reason": REASONS[int(e[gk.REASON])],
            }
        )
    return out


def _robot_neurons(
    snapshot: Snapshot, raw: NDArray[np.float64], deg: NDArray[np.bool_], headings: NDArray[np.float64], level: float
) -> tuple[list[list[float] | None], list[int | None]]:
    """The SOM part's neuron columns of robot-frame rows ``raw`` ``(m, L)`` as sent, from their world-frame bearings
    under the geometric measure's estimated ``headings`` ``(m,)`` (radians; NaN where it fixed none, and those rows
    get ``None``): the SOM was trained on world-frame bearings."""
    m = raw.shape[0]
    P: list[list[float] | None] = [None] * m
    best: list[int | None] = [None] * m
    fixed = np.flatnonzero(np.isfinite(headings))
    if fixed.size:
        world = np.ascontiguousarray(to_world(raw_to_radians(raw[fixed], deg[fixed]), headings[fixed]))
        rows, tops, _ = neuron_columns(snapshot, world, np.zeros(fixed.size, dtype=np.bool_), "mahalanobis", level)
        for k, row, top in zip(fixed.tolist(), rows.tolist(), tops, strict=True):
            P[k], best[k] = row, top
    return P, best


def som_only_fields(
    snapshot: Snapshot,
    group: list[BearingQuery],
    raw: NDArray[np.float64],
    deg: NDArray[np.bool_],
    metric: str,
    level: float,
    centres: Centres,
) -> list[EstimateFields]:
    """Estimates from the SOM part alone, for bearings ``raw`` ``(m, L)`` as sent (rows in degrees where ``deg``;
    the snapshot has no usable cells).

    ``unknown`` is the chi-square test on the best neuron.  With a calibration
    (training rows that carried a position or cell) ``cell``, ``probabilities``
    and ``position`` come from it: the calibrated neurons' centroids weighted
    by probability, or the cell centres weighted by cell probability when the
    calibration had cells but no positions; without one they are ``None``.
    ``position_covariance`` is that of the cell centres under the cell probabilities.
    """
    som = snapshot.som
    assert som is not None
    P, best, unknown = neuron_columns(snapshot, raw, deg, metric, level)
    neurons = P.tolist()
    cells: list[list[float]] | None = None
    pos: list[list[float]] | None = None
    cov: list[list[float]] | None = None
    if som.has_calibration:
        C, xy = som.cell_estimate(P)
        cells, pos = C.tolist(), (C @ centres.centres if xy is None else xy).tolist()
        cov = centres.moments(C)
    out: list[EstimateFields] = []
    for i, q in enumerate(group):
        out.append(
            {
                "cell": None if cells is None else int(np.argmax(cells[i])) + 1,
                "probabilities": None if cells is None else cells[i],
                "position": None if pos is None else {"x": pos[i][0], "y": pos[i][1]},
                "unknown": unknown[i],
                "metric": metric,
                "model_version": snapshot.version,
                "robot_id": q.robot_id,
                "t": q.t,
                "neuron": best[i],
                "neuron_probabilities": neurons[i],
                "position_covariance": None if cov is None else covariance_fields(*cov[i]),
                "heading": None,
                "heading_std": None,
                "unknown_reason": "the bearings fit no neuron well (chi-square test)" if unknown[i] else None,
            }
        )
    return out
