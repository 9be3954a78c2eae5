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
    """A snapshot's cell centres ``(K, 2)`` (C-ordered, metres) and the weights of their moments.

    :meth:`moments` is the one vectorised computation per group a cell posterior's covariance costs: one matrix
    product of the locator's rows with weights ``dx^2, dx dy, dy^2, dx, dy`` of each centre from the room's
    middle (zero rows for the columns after the ``K`` probabilities, so no slice of the rows is made);
    :func:`covariance_fields` turns a row of it into the 2 x 2 matrix with three products.  Moments about the
    room's middle lose little to rounding in the difference.
    """

    __slots__ = ("_by_width", "centres")

    def __init__(self, snapshot: Snapshot) -> None:
        w = snapshot.world
        self.centres = np.ascontiguousarray(snapshot.centres)
        d = self.centres - np.array([w.width / 2.0, w.height / 2.0])
        K = d.shape[0]
        weights = np.column_stack([d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2, d[:, 0], d[:, 1]])
        located = np.zeros((K + 4, 5))  # a cell locator's row: K probabilities, the position, cell and unknown
        located[:K] = weights
        self._by_width = {K: weights, K + 4: located}

    def moments(self, rows: NDArray[np.float64]) -> list[list[float]]:
        """Per row of ``rows`` ``(m, K)`` (a posterior) or ``(m, K + 4)`` (a cell locator's rows) the moments
        ``[E dx^2, E dx dy, E dy^2, E dx, E dy]`` of the cell centres under the posterior."""
        return (rows @ self._by_width[rows.shape[1]]).tolist()


def covariance_fields(mo: list[float]) -> list[list[float]]:
    """``[[sxx, sxy], [sxy, syy]]`` (m²) from a row of :meth:`Centres.moments` (variances never below 0)."""
    dx, dy = mo[3], mo[4]
    sxy = mo[1] - dx * dy
    return [[max(mo[0] - dx * dx, 0.0), sxy], [sxy, max(mo[2] - dy * dy, 0.0)]]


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
    som = None if robot else snapshot.som
    P = None if som is None else som.neuron_proba(raw_to_radians(raw, deg), "mahalanobis", level)[0]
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
                "neuron": None if P is None else int(np.argmax(P[k])) + 1,
                "neuron_probabilities": None if P is None else P[k].tolist(),
                "position_covariance": [[sxx, sxy], [sxy, syy]] if fixed else None,
                "heading": heading if heading == heading else None,
                "heading_std": heading_var**0.5 if heading_var == heading_var and heading_var < np.inf else None,
                "unknown_reason": REASONS[int(e[gk.REASON])],
            }
        )
    return out


def som_only_fields(
    snapshot: Snapshot, group: list[BearingQuery], X: NDArray[np.float64], metric: str, level: float, centres: Centres
) -> list[EstimateFields]:
    """Estimates from the SOM part alone, for radians ``X`` ``(m, L)`` (the snapshot has no usable cells).

    ``unknown`` is the chi-square test on the best neuron.  With a calibration
    (training rows that carried a position or cell) ``cell``, ``probabilities``
    and ``position`` come from it: the calibrated neurons' centroids weighted
    by probability, or the cell centres weighted by cell probability when the
    calibration had cells but no positions; without one they are ``None``.
    ``position_covariance`` is that of the cell centres under the cell probabilities.
    """
    som = snapshot.som
    assert som is not None
    P, unknown = som.neuron_proba(X, metric, level)
    best = (np.argmax(P, axis=1) + 1).tolist()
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
                "unknown": bool(unknown[i]),
                "metric": metric,
                "model_version": snapshot.version,
                "robot_id": q.robot_id,
                "t": q.t,
                "neuron": best[i],
                "neuron_probabilities": P[i].tolist(),
                "position_covariance": None if cov is None else covariance_fields(cov[i]),
                "heading": None,
                "heading_std": None,
                "unknown_reason": "the bearings fit no neuron well (chi-square test)" if unknown[i] else None,
            }
        )
    return out
